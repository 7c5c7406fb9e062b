"""ROS 2 bags: the one owner of the episode bag format (docs/design.md, "Data").

One episode is one rosbag2 directory, `<name>/metadata.yaml` + `<name>/<name>.mcap`, written with `rosbags`
using standard ROS 2 Humble message types, so Foxglove, `ros2 bag`, `rosbags` and the `mcap` tools all read it.

Design choices:
- MCAP storage with zstd-compressed chunks (rosbags' `CompressionMode.STORAGE`; metadata.yaml then records no
  bag-level compression, as `ros2 bag record --storage mcap --storage-preset-profile zstd_fast` does). Message
  compression is avoided on purpose: rosbag2 forbids it for MCAP (ros2/rosbag2#1782).
- rosbag2 metadata version 8 (`BAG_VERSION`): rosbags writes only 8 or 9, and 9 changed how QoS profiles are
  stored, which older readers (Humble) do not parse.
- Crash safety: the bag is written as `<name>.partial/<name>/` and renamed to `<name>/` only after a
  successful close; on any exception the `.partial` directory is removed. `BagReader` refuses anything under
  a `.partial` directory, so a half-written episode never looks complete.
- Episode metadata (task, seed, instruction, memory variable, success, ...) is stored twice: as JSON under
  `custom_data["dimwam"]` in metadata.yaml, and as `/episode/info` (`std_msgs/msg/String`, JSON) at the first
  timestamp and again, final, at the last timestamp, because success is only known at the end and Foxglove
  shows topics, not metadata.yaml.
- Images are `sensor_msgs/msg/CompressedImage` with `format` exactly "jpeg" or "png", `frame_id` = camera.

Timestamps are int nanoseconds everywhere; `header.stamp` equals the bag timestamp.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, NamedTuple, Sequence

import cv2
import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML  # rosbags' own YAML dependency

from pipeline.jsonio import json_default
from pipeline.errors import BagError

BAG_VERSION = 8  # rosbag2 metadata version; see the module docstring
CUSTOM_DATA_KEY = "dimwam"  # custom_data key holding the episode metadata JSON
INFO_TOPIC = "/episode/info"
# The episode topics, for every writer and reader of the bags. Demonstrations and rollouts:
CAMERA_PREFIX = "/camera"  # image_topic(camera): /camera/<camera>/image/compressed
JOINT_STATES_TOPIC = "/joint_states"
TF_TOPIC = "/tf"
ACTION_TOPIC = "/action"  # the executed action
STAGE_TOPIC = "/task/stage"  # the stage's name at each change, "end:success" or "end:failure" at the end
STAGE_INDEX_TOPIC = "/task/stage_index"
EVENT_TOPIC = "/task/event"
# rollouts only (pipeline/policy.py): what the model thought
PREDICTION_PREFIX = "/prediction"  # image_topic(camera, PREDICTION_PREFIX): the imagined next frame
PREDICTED_ACTION_TOPIC = PREDICTION_PREFIX + "/action"
MEMORY_TOKENS_TOPIC = "/memory/tokens"
MEMORY_BANK_KINDS = ("time", "mass", "valid")  # memory_bank_topic(k, kind)
PROGRESS_TOPIC = "/progress"
PARTIAL_SUFFIX = ".partial"
MCAP_MAGIC = b"\x89MCAP0\r\n"  # the first and last 8 bytes of every MCAP file (mcap spec, "Magic")
IMAGE_FORMATS = ("jpeg", "png")

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
_T = TYPESTORE.types

# Latched: a late subscriber (ros2 bag play, a Foxglove panel opened mid-playback) still gets the info.
_ZERO = QosTime(sec=0, nsec=0)
LATCHED_QOS = Qos(
    history=QosHistory.KEEP_LAST,
    depth=1,
    reliability=QosReliability.RELIABLE,
    durability=QosDurability.TRANSIENT_LOCAL,
    deadline=_ZERO,
    lifespan=_ZERO,
    liveliness=QosLiveliness.AUTOMATIC,
    liveliness_lease_duration=_ZERO,
    avoid_ros_namespace_conventions=False,
)


_json_default = json_default


def _dumps(meta: Mapping[str, Any]) -> str:
    try:
        return json.dumps(dict(meta), default=_json_default)
    except (TypeError, ValueError) as exc:
        raise BagError(f"bag metadata is not JSON-serialisable ({exc}); pass plain numbers, strings, lists, dicts") from None


def _stamp(t_ns: int) -> Any:
    t_ns = int(t_ns)
    if t_ns < 0:
        raise BagError(f"negative bag timestamp {t_ns} ns; timestamps are nanoseconds since the episode start")
    return _T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def _header(t_ns: int, frame_id: str) -> Any:
    return _T["std_msgs/msg/Header"](stamp=_stamp(t_ns), frame_id=frame_id)


def encode_image(image_rgb: np.ndarray, fmt: str = "jpeg", quality: int = 90) -> bytes:
    """Encode an RGB uint8 (H, W, 3) or grey (H, W) image as JPEG or PNG bytes."""
    if fmt not in IMAGE_FORMATS:
        raise BagError(f"image format {fmt!r} is not supported; use one of {IMAGE_FORMATS}")
    img = np.asarray(image_rgb)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise BagError(f"image must be uint8 (H, W, 3) RGB or (H, W) grey, got {img.dtype} {img.shape}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)  # OpenCV encodes BGR
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", img, params)
    if not ok:
        raise BagError(f"OpenCV failed to encode a {img.shape} image as {fmt}")
    return buf.tobytes()


def _sniff_format(data: bytes) -> str | None:
    if data[:2] == b"\xff\xd8":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    return None


def decode_image(msg: Any) -> np.ndarray:
    """A `sensor_msgs/msg/CompressedImage` → RGB uint8 (H, W, 3) (or (H, W) if it was stored grey)."""
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise BagError(f"cannot decode a {msg.format!r} image of {buf.size} bytes; the bag may be corrupt")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img


def decode_array(msg: Any) -> tuple[np.ndarray, list[str]]:
    """A `std_msgs/msg/Float64MultiArray` written by `write_array` → (values shaped by its dims, labels)."""
    data = np.asarray(msg.data, dtype=np.float64)[msg.layout.data_offset :]
    dims = list(msg.layout.dim)
    shape = tuple(int(d.size) for d in dims) if dims else (data.size,)
    labels = dims[-1].label.split(",") if dims and dims[-1].label else []
    return data.reshape(shape), labels


def image_topic(camera: str, prefix: str = CAMERA_PREFIX) -> str:
    return f"{prefix}/{camera}/image/compressed"


def memory_bank_topic(k: int, kind: str) -> str:
    """`/memory/bank_<k>/<kind>`, kind one of MEMORY_BANK_KINDS."""
    return f"/memory/bank_{k}/{kind}"


_MEMORY_BANK_RE = re.compile(rf"^/memory/bank_(\d+)/({'|'.join(MEMORY_BANK_KINDS)})$")


def parse_memory_bank_topic(topic: str) -> tuple[int, str] | None:
    """(k, kind) of a `memory_bank_topic`, None for any other topic."""
    m = _MEMORY_BANK_RE.match(topic)
    return (int(m.group(1)), m.group(2)) if m else None


def bag_name(task: str, seed: int) -> str:
    """An episode bag's directory name, in collection and replay alike: `<task>_<seed>`, the seed 7 digits."""
    return f"{task}_{seed:07d}"


def remove_stale_bag(path: str | os.PathLike) -> None:
    """Delete the bag at `path` and any `.partial` leftover of it, so that its episode is written anew."""
    p = Path(path)
    for stale in (p, p.with_name(p.name + PARTIAL_SUFFIX)):
        if stale.exists():
            shutil.rmtree(stale)


def is_partial(path: str | os.PathLike) -> bool:
    """True for a bag directory still being written (or left over by a crash)."""
    p = Path(path)
    return p.name.endswith(PARTIAL_SUFFIX) or p.parent.name.endswith(PARTIAL_SUFFIX)


def _expected_topics(metadata_yaml: Path) -> dict[str, int]:
    """topic -> message count, as metadata.yaml records them."""
    info = (YAML(typ="safe").load(metadata_yaml.read_text("utf8")) or {}).get("rosbag2_bagfile_information") or {}
    return {t["topic_metadata"]["name"]: int(t["message_count"]) for t in info.get("topics_with_message_count") or []}


def bag_problem(path: str | os.PathLike, deep: bool = False) -> str | None:
    """Why `path` is not a complete bag (a phrase), or None. Complete: a rosbag2 directory, not `.partial`,
    whose MCAP file has its summary and footer (the mcap library reads them from the end: a truncated file has
    none) with a channel for every topic metadata.yaml lists. With `deep`, every chunk also decompresses and
    every topic holds the messages metadata.yaml counts. (rosbags writes no chunk CRCs, so a flipped byte inside
    a chunk is found only when it breaks the zstd frame or the record structure.)"""
    from mcap.reader import make_reader

    p = Path(path)
    if is_partial(p):
        return "is half-written (.partial)"
    if not p.is_dir() or not (p / "metadata.yaml").is_file():
        return "is missing (no metadata.yaml)"
    mcaps = sorted(p.glob("*.mcap"))
    if len(mcaps) != 1:
        return f"has {len(mcaps)} .mcap files, not 1"
    try:
        expected = _expected_topics(p / "metadata.yaml")
        with open(mcaps[0], "rb") as f:
            f.seek(max(0, mcaps[0].stat().st_size - len(MCAP_MAGIC)))
            if f.read() != MCAP_MAGIC:  # a complete MCAP file ends with its footer and the magic
                return f"is truncated ({mcaps[0].name} does not end with the MCAP footer)"
            f.seek(0)
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None:
                return f"has no MCAP summary ({mcaps[0].name} is truncated)"
            if missing := sorted(set(expected) - {c.topic for c in summary.channels.values()}):
                return f"lacks topics {missing}"
            if deep:
                counts = Counter(channel.topic for _, channel, _ in reader.iter_messages())
                if wrong := {t: counts[t] for t, n in expected.items() if counts[t] != n}:
                    return f"holds {wrong} messages where metadata.yaml counts {({t: expected[t] for t in wrong})}"
    except Exception as exc:  # noqa: BLE001 - mcap and ruamel raise many types for a damaged file
        return f"is damaged ({type(exc).__name__}: {exc})".replace("\n", " ")[:200]
    return None


def is_complete_bag(path: str | os.PathLike) -> bool:
    """A finished bag (`bag_problem` finds nothing): metadata.yaml, not `.partial`, an MCAP file with its summary."""
    return bag_problem(path) is None


def find_bags(root: str | os.PathLike) -> list[Path]:
    """Complete bag directories directly under `root`, sorted by name (`.partial` leftovers skipped)."""
    r = Path(root)
    return sorted(p for p in r.iterdir() if is_complete_bag(p)) if r.is_dir() else []


class BagWriter:
    """Write one episode as a rosbag2 (MCAP, zstd chunks) directory at `path`.

    Use as a context manager; the bag appears at `path` only when the `with` block exits cleanly:

        with BagWriter("data/bags/ep_000", {"task": "press_button", "seed": 3}) as bag:
            bag.write_image("head", t, rgb)
            ...
            bag.update_metadata(success=True)
    """

    def __init__(self, path: str | os.PathLike, metadata: Mapping[str, Any] | None = None) -> None:
        self.path = Path(path)
        if not self.path.name or self.path.name.endswith(PARTIAL_SUFFIX):
            raise BagError(f"bad bag name {str(self.path)!r}; name the episode directory, without {PARTIAL_SUFFIX}")
        if self.path.exists():
            raise BagError(f"bag {self.path} already exists; delete it or write to another name")
        self._meta: dict[str, Any] = {}
        self.update_metadata(**dict(metadata or {}))
        self._partial = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self._writer: Writer | None = None
        self._conns: dict[str, tuple[Any, str]] = {}  # topic -> (connection, msgtype)
        self._t_first: int | None = None
        self._t_last = 0

    # -- lifecycle -------------------------------------------------------------------------------------

    def open(self) -> "BagWriter":
        if self._writer is not None:
            raise BagError(f"bag {self.path} is already open")
        if self._partial.exists():  # a crashed earlier attempt at this episode: it is redone from scratch
            shutil.rmtree(self._partial)
        self._partial.mkdir(parents=True)
        writer = Writer(self._partial / self.path.name, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)  # zstd MCAP chunks
        writer.open()
        self._writer = writer
        return self

    def close(self) -> Path:
        """Write the final `/episode/info`, finish the bag and move it to its final name."""
        writer = self._require_open()
        try:
            if self._t_first is None:  # an empty episode still carries its info
                self._write_info(0)
            self._write_info(self._t_last)
            writer.set_custom_data(CUSTOM_DATA_KEY, _dumps(self._meta))
            writer.close()
            self._writer = None
            os.rename(self._partial / self.path.name, self.path)
            self._partial.rmdir()
        except BaseException:
            self.abort()
            raise
        return self.path

    def abort(self) -> None:
        """Drop the bag being written; nothing complete-looking is left behind."""
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.abort()
            except Exception:  # noqa: BLE001 - the directory is removed below anyway
                pass
        shutil.rmtree(self._partial, ignore_errors=True)

    def __enter__(self) -> "BagWriter":
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- metadata --------------------------------------------------------------------------------------

    @property
    def metadata(self) -> dict[str, Any]:
        return dict(self._meta)

    def update_metadata(self, **kv: Any) -> None:
        """Merge keys into the episode metadata (e.g. `success=` once the episode has ended)."""
        merged = {**self._meta, **kv}
        _dumps(merged)  # fail now, not at close
        self._meta = merged

    # -- generic write -------------------------------------------------------------------------------

    def _require_open(self) -> Writer:
        if self._writer is None:
            raise BagError(f"bag {self.path} is not open; use `with BagWriter(...) as bag:`")
        return self._writer

    def _connection(self, topic: str, msgtype: str, qos: Sequence[Qos] = ()) -> Any:
        entry = self._conns.get(topic)
        if entry is None:
            conn = self._require_open().add_connection(
                topic, msgtype, typestore=TYPESTORE, offered_qos_profiles=list(qos)
            )
            self._conns[topic] = (conn, msgtype)
            return conn
        conn, known = entry
        if known != msgtype:
            raise BagError(f"topic {topic} already carries {known}, cannot also write {msgtype}; use another topic")
        return conn

    def write(self, topic: str, t_ns: int, msg: Any, msgtype: str | None = None) -> None:
        """Write any Humble message object (built from `pipeline.bag.TYPESTORE.types`)."""
        writer = self._require_open()
        msgtype = msgtype or msg.__msgtype__
        t_ns = int(t_ns)
        if self._t_first is None and topic != INFO_TOPIC:
            self._t_first = t_ns
            self._write_info(t_ns)
        conn = self._connection(topic, msgtype, (LATCHED_QOS,) if topic == INFO_TOPIC else ())
        writer.write(conn, t_ns, TYPESTORE.serialize_cdr(msg, msgtype))
        self._t_last = max(self._t_last, t_ns)

    def _write_info(self, t_ns: int) -> None:
        self.write(INFO_TOPIC, t_ns, _T["std_msgs/msg/String"](data=_dumps(self._meta)))

    # -- typed helpers ---------------------------------------------------------------------------------

    def write_image(
        self,
        camera: str,
        t_ns: int,
        image_rgb: np.ndarray | bytes,
        fmt: str = "jpeg",
        quality: int = 90,
        prefix: str = CAMERA_PREFIX,
    ) -> None:
        """`{prefix}/{camera}/image/compressed` ← RGB uint8 (H, W, 3), or bytes already encoded as `fmt`."""
        if isinstance(image_rgb, (bytes, bytearray, memoryview)):
            data = bytes(image_rgb)
            if fmt not in IMAGE_FORMATS or _sniff_format(data) != fmt:
                raise BagError(f"camera {camera}: encoded bytes are not {fmt!r}; pass fmt='jpeg' or 'png' matching the data")
        else:
            data = encode_image(image_rgb, fmt, quality)
        msg = _T["sensor_msgs/msg/CompressedImage"](
            header=_header(t_ns, camera), format=fmt, data=np.frombuffer(data, dtype=np.uint8)
        )
        self.write(image_topic(camera, prefix), t_ns, msg)

    def write_joint_state(
        self,
        t_ns: int,
        names: Sequence[str],
        position: Iterable[float],
        velocity: Iterable[float] | None = None,
        topic: str = JOINT_STATES_TOPIC,
    ) -> None:
        """`sensor_msgs/msg/JointState` (radians, rad/s; effort left empty)."""
        pos = np.asarray(position, dtype=np.float64).ravel()
        vel = np.asarray(velocity, dtype=np.float64).ravel() if velocity is not None else np.zeros(0)
        if len(names) != pos.size or vel.size not in (0, pos.size):
            raise BagError(f"{topic}: {len(names)} names, {pos.size} positions, {vel.size} velocities; sizes must match")
        msg = _T["sensor_msgs/msg/JointState"](
            header=_header(t_ns, ""), name=[str(n) for n in names], position=pos, velocity=vel, effort=np.zeros(0)
        )
        self.write(topic, t_ns, msg)

    def write_tf(
        self,
        t_ns: int,
        transforms: Mapping[str, tuple[Sequence[float], Sequence[float]]],
        parent: str = "world",
        topic: str = TF_TOPIC,
    ) -> None:
        """`tf2_msgs/msg/TFMessage`: {child_frame: (position xyz, quaternion xyzw)} relative to `parent`."""
        out = []
        for child, (pos, quat) in transforms.items():
            p = np.asarray(pos, dtype=np.float64).ravel()
            q = np.asarray(quat, dtype=np.float64).ravel()
            if p.size != 3 or q.size != 4:
                raise BagError(f"{topic}: frame {child} needs (xyz, quaternion xyzw), got sizes {p.size}, {q.size}")
            out.append(
                _T["geometry_msgs/msg/TransformStamped"](
                    header=_header(t_ns, parent),
                    child_frame_id=str(child),
                    transform=_T["geometry_msgs/msg/Transform"](
                        translation=_T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                        rotation=_T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                    ),
                )
            )
        self.write(topic, t_ns, _T["tf2_msgs/msg/TFMessage"](transforms=out))

    def write_array(self, topic: str, t_ns: int, values: Any, labels: Sequence[str] | None = None) -> None:
        """`std_msgs/msg/Float64MultiArray`, row-major, one dim per axis; `labels` (comma-joined) name the
        entries of the last axis (e.g. the 8 action components). Read back with `decode_array`."""
        arr = np.asarray(values, dtype=np.float64)
        if arr.ndim == 0:
            arr = arr.reshape(1)
        if labels is not None and len(labels) != arr.shape[-1]:
            raise BagError(f"{topic}: {len(labels)} labels for a last axis of {arr.shape[-1]}; give one per entry")
        dims = []
        for i, size in enumerate(arr.shape):
            last = i == arr.ndim - 1
            label = ",".join(labels) if (last and labels) else ("" if last else f"axis{i}")
            dims.append(
                _T["std_msgs/msg/MultiArrayDimension"](
                    label=label, size=int(size), stride=int(np.prod(arr.shape[i:], dtype=np.int64))
                )
            )
        layout = _T["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0)
        self.write(topic, t_ns, _T["std_msgs/msg/Float64MultiArray"](layout=layout, data=arr.ravel()))

    def write_string(self, topic: str, t_ns: int, text: str) -> None:
        """`std_msgs/msg/String` (e.g. `/task/stage`, `/task/event`)."""
        self.write(topic, t_ns, _T["std_msgs/msg/String"](data=str(text)))

    def write_int(self, topic: str, t_ns: int, value: int) -> None:
        """`std_msgs/msg/Int32` (e.g. `/task/stage_index`)."""
        self.write(topic, t_ns, _T["std_msgs/msg/Int32"](data=int(value)))


def _read_custom_data(metadata_yaml: Path) -> dict[str, str]:
    """rosbag2 `custom_data` (absent before metadata version 6, or when the writer set none)."""
    info = YAML(typ="safe").load(metadata_yaml.read_text("utf8")) or {}
    return (info.get("rosbag2_bagfile_information") or {}).get("custom_data") or {}


class TopicInfo(NamedTuple):
    msgtype: str
    count: int


class BagReader:
    """Read one complete episode bag: `.metadata`, `.topics`, `messages()`.

    Refuses (BagError, one line) anything that is not a finished rosbag2 directory.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        p = self.path
        if not p.exists():
            raise BagError(f"no bag at {p}; check the path (bags are directories with a metadata.yaml)")
        if is_partial(p):
            raise BagError(f"{p} is a half-written bag ({PARTIAL_SUFFIX}); delete it and re-collect that episode")
        if not p.is_dir() or not (p / "metadata.yaml").is_file():
            raise BagError(f"{p} is not a rosbag2 directory (no metadata.yaml); pass an episode bag directory")
        try:
            with Reader(p) as reader:
                self.topics: dict[str, TopicInfo] = {
                    c.topic: TopicInfo(c.msgtype, c.msgcount) for c in reader.connections
                }
                self.start_ns: int = reader.start_time
                self.end_ns: int = reader.end_time  # one past the last message
                self.message_count: int = reader.message_count
        except Exception as exc:  # noqa: BLE001 - rosbags raises several types for a broken bag
            raise BagError(f"cannot read bag {p}: {exc}".replace("\n", " ")) from None
        custom = _read_custom_data(p / "metadata.yaml")
        if CUSTOM_DATA_KEY in custom:
            self.metadata: dict[str, Any] = json.loads(custom[CUSTOM_DATA_KEY])
        else:  # a bag from another writer: fall back to the final /episode/info message
            infos = [m.data for _, _, m in self.messages([INFO_TOPIC])]
            self.metadata = json.loads(infos[-1]) if infos else {}

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """Yield (topic, t_ns, message) in time order, deserialised with the Humble typestore."""
        wanted = set(topics) if topics is not None else None
        with Reader(self.path) as reader:
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            if not conns:
                return
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield conn.topic, t_ns, TYPESTORE.deserialize_cdr(raw, conn.msgtype)

    decode_image = staticmethod(decode_image)
    decode_array = staticmethod(decode_array)
