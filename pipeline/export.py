"""`dimwam export --format lerobot`: a dimwam dataset as a LeRobotDataset in its v3.0 layout (issue 25).

What is written (LeRobot's `lerobot/datasets/utils.py` constants, codebase version "v3.0"):

    OUT/meta/info.json                          features, fps, splits, paths; total episodes/frames/tasks
    OUT/meta/stats.json                         per feature: min, max, mean, std, count, q01/q10/q50/q90/q99
    OUT/meta/tasks.parquet                      task_index, indexed by the task string (the instruction)
    OUT/meta/episodes/chunk-000/file-000.parquet  one row per episode: length, tasks, where its rows and video
                                                segments are, its stats (stats/<feature>/<stat>), and the memory
                                                metadata (dimwam/*: memory variable, value, evidence, decision)
    OUT/data/chunk-000/file-000.parquet         one row per control step
    OUT/videos/observation.images.<cam>/chunk-000/file-000.mp4   all episodes of one camera, back to back

Time base. A row is one control step at the dataset's control rate (20 Hz): `action` is the 8-dim absolute
joint + gripper command of that step and `observation.state` the measured joints and gripper fingers before it.
The simulator renders a frame only every `frame_stride` steps (4: 5 Hz); a row's image is the latest frame
rendered at or before its step (a zero-order hold, as a camera slower than the control loop gives), and
`observation.image_step` says at which step of the episode it was rendered, so `frame_index % frame_stride == 0`
selects the rows whose frame is fresh. Nothing is interpolated or dropped.

Video: LeRobot's defaults, AV1 (libsvtav1) in yuv420p, crf 30, a key frame every 2 frames: lossy, so decoded
frames are close to the store's, not equal (docs/lerobot.md has the measured error). `lossless=True` writes
H.264 in RGB with qp 0 (libx264rgb), which decodes to the stored pixels exactly; with x264's long key-frame
interval the held frames cost almost nothing, so it is no larger here (docs/lerobot.md), but a random frame
decodes from up to 250 frames back, slower for a training loader than AV1's key frame every 2.

Atomic: everything is written under OUT's sibling `.OUT.partial` and renamed to OUT at the end, so a killed
export leaves no directory at OUT that looks like a dataset; the next export removes the leftover.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from fractions import Fraction
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline.dataset import store_path
from pipeline.errors import DimwamError
from pipeline.store import EpisodeStore

CODEBASE_VERSION = "v3.0"
FORMATS = ("lerobot",)
CHUNKS_SIZE, DATA_FILE_MB, VIDEO_FILE_MB = 1000, 100, 200  # LeRobot's defaults (written into info.json)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES, keys q01 ... q99
LOSSY = ("libsvtav1", {"g": "2", "crf": "30"}, "yuv420p")  # LeRobot's encode_video_frames defaults
LOSSLESS = ("libx264rgb", {"qp": "0"}, "rgb24")
FINGERS = ("gripper_finger_left", "gripper_finger_right")
STEP_KEYS = ("action", "joint_pos", "gripper_qpos", "stage")  # the step arrays a row is made of


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


def _stats(x: np.ndarray, axis) -> dict[str, list]:
    """LeRobot's per-feature statistics (compute_stats.get_feature_stats), as JSON-ready lists."""
    x = x.astype(np.float64)
    out = {"min": x.min(axis), "max": x.max(axis), "mean": x.mean(axis), "std": x.std(axis)}
    out.update({f"q{round(q * 100):02d}": np.quantile(x, q, axis=axis) for q in QUANTILES})
    return {**{k: np.asarray(v).tolist() for k, v in out.items()}, "count": [int(x.shape[0])]}


def _pixel_histogram(frames: np.ndarray, held: np.ndarray) -> np.ndarray:
    """(3, 256) counts of each channel's pixel values over the held frames (each rendered frame as often as rows
    show it), from the rendered frames alone."""
    repeats = np.bincount(held, minlength=len(frames)).astype(np.float64)
    weights = np.broadcast_to(repeats[:, None, None, None], frames.shape).reshape(-1)
    index = (np.arange(3, dtype=np.int64) * 256 + frames.astype(np.int64)).reshape(-1)  # channel-major bins
    return np.bincount(index, weights=weights, minlength=3 * 256).reshape(3, 256)


def _image_stats(hist: np.ndarray, frames: int) -> dict[str, list]:
    """LeRobot's image stats per channel in [0, 1], shaped (3, 1, 1), exactly, from pixel-value counts (numpy's
    default linear quantiles between order statistics); `count` is the number of frames, as LeRobot's."""
    values = np.arange(256) / 255.0
    n = hist.sum(1)
    mean = (hist * values).sum(1) / n
    out = {"min": [], "max": [], "mean": mean, "std": np.sqrt((hist * (values - mean[:, None]) ** 2).sum(1) / n)}
    cum = np.cumsum(hist, 1)
    for c in range(3):
        nz = np.flatnonzero(hist[c])
        out["min"].append(values[nz[0]])
        out["max"].append(values[nz[-1]])
    for q in QUANTILES:
        pos = q * (n - 1)
        lo = np.array([values[np.searchsorted(cum[c], np.floor(pos[c]), side="right")] for c in range(3)])
        hi = np.array([values[np.searchsorted(cum[c], np.ceil(pos[c]), side="right")] for c in range(3)])
        out[f"q{round(q * 100):02d}"] = lo + (hi - lo) * (pos - np.floor(pos))
    return {**{k: [[[float(x)]] for x in v] for k, v in out.items()}, "count": [int(frames)]}


class _Video:
    """One camera's mp4: every episode's held frames back to back, pts = the row's global index at fps."""

    def __init__(self, path: Path, fps: int, size: int, lossless: bool):
        import av

        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
        codec, options, pix_fmt = LOSSLESS if lossless else LOSSY
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(codec, rate=fps, options=dict(options))
        self.stream.width = self.stream.height = size
        self.stream.pix_fmt = pix_fmt
        self.stream.time_base = Fraction(1, fps)
        self.av, self.pts, self.fps = av, 0, fps

    def write(self, frames: np.ndarray) -> None:
        for im in frames:
            frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(im), format="rgb24")
            frame.pts = self.pts
            self.pts += 1
            for packet in self.stream.encode(frame):
                self.container.mux(packet)

    def close(self) -> dict[str, Any]:
        for packet in self.stream.encode():
            self.container.mux(packet)
        info = {"video.height": self.stream.height, "video.width": self.stream.width,
                "video.codec": self.stream.codec_context.codec.canonical_name, "video.pix_fmt": self.stream.pix_fmt,
                "video.is_depth_map": False, "video.fps": self.fps,
                "video.channels": 3, "has_audio": False}
        self.container.close()
        return info


def _features(cameras: list[str], size: int, joint_names: list[str], fps: int) -> dict[str, dict]:
    state_names = [f"{j}.pos" for j in joint_names[:7]] + [f"{f}.pos" for f in FINGERS]
    feats: dict[str, dict] = {
        "observation.state": {"dtype": "float32", "shape": [9], "names": state_names},
        "action": {"dtype": "float32", "shape": [8], "names": list(joint_names)},
        "observation.image_step": {"dtype": "int64", "shape": [1], "names": None},
        "stage": {"dtype": "int64", "shape": [1], "names": None},
    }
    for c in cameras:
        feats[video_key(c)] = {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"]}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):  # LeRobot's DEFAULT_FEATURES
        feats[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    return feats


def _data_schema():
    import pyarrow as pa

    return pa.schema([("observation.state", pa.list_(pa.float32(), 9)), ("action", pa.list_(pa.float32(), 8)),
                      ("observation.image_step", pa.int64()), ("stage", pa.int64()), ("timestamp", pa.float32()),
                      ("frame_index", pa.int64()), ("episode_index", pa.int64()), ("index", pa.int64()),
                      ("task_index", pa.int64())])


def _memory_columns(info: dict, source: int, seed: int, success: bool) -> dict[str, Any]:
    """The task's memory metadata, one row per episode (filter or stratify by the answer: `dimwam/value` is the
    JSON of the memory variable's value, e.g. "2" for start mat 2)."""
    evidence = info.get("evidence") or [None, None]
    return {
        "dimwam/source_episode": source, "dimwam/seed": seed, "dimwam/success": bool(success),
        "dimwam/task": info.get("task"), "dimwam/tmc": info.get("tmc"),
        "dimwam/memory_variable": info.get("memory_variable"), "dimwam/value": json.dumps(info.get("value")),
        "dimwam/n_choices": info.get("n_choices"), "dimwam/chance": info.get("chance"),
        "dimwam/evidence_from_step": evidence[0], "dimwam/evidence_to_step": evidence[1],
        "dimwam/decision_step": info.get("decision_step"),
        "dimwam/stage_names": list(info.get("stage_names") or []),
        "dimwam/stage_steps": [int(s) for s in info.get("stage_steps") or []],
        "dimwam/variant": json.dumps(info.get("variant")),
    }


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas writes LeRobot's: a `task_index` column indexed by the task string (the
    pandas metadata makes `pd.read_parquet` restore that index; pandas itself is not needed to write it)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {"index_columns": ["task"], "column_indexes": [],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": "task", "field_name": "task", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def _episode_arrays(store: EpisodeStore, i: int, cameras: list[str]) -> dict[str, np.ndarray]:
    """Episode `i`'s arrays the export writes, and no others (`EpisodeStore.episode` would also read its latents)."""
    ss, fs = store.step_slice(i), store.frame_slice(i)
    out = {k: store.read(k, ss.start, ss.stop) for k in STEP_KEYS if k in store.step_keys}
    out.update({k: store.read(k, fs.start, fs.stop) for k in ("frame_step", *(f"image_{c}" for c in cameras))})
    return out


def _refuse_out(out: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not (out / "meta" / "info.json").exists():
        raise DimwamError(f"{out} exists and is not a LeRobot dataset; give --out a new directory")
    if not overwrite:
        raise DimwamError(f"{out} already holds a LeRobot dataset; pass --overwrite to replace it, or another --out")


def export_lerobot(src: str | Path, out: str | Path, include_failed: bool = False, lossless: bool = False,
                   overwrite: bool = False, on_plan: Callable[[int], None] | None = None,
                   on_episode: Callable[[], None] | None = None) -> dict[str, Any]:
    """Write the dataset at `src` (a collection dir or its dataset.zarr) as a LeRobotDataset at `out`.

    Only the expert's successful episodes unless `include_failed` (dimwam trains on those alone); episode indices
    are renumbered 0.. contiguously and `dimwam/source_episode` names the store's. Returns a summary (episodes,
    rows, bytes, seconds)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    t0 = time.monotonic()
    sp = store_path(src)
    if not sp.exists():
        raise DimwamError(f"{src} does not exist; give a directory written by `dimwam collect`")
    store = EpisodeStore.open(sp)
    store.require_intact()
    if store.repairing:
        raise DimwamError(f"{sp} has an unfinished repair; finish it with `dimwam collect --repair {src}` first")
    out = Path(out)
    _refuse_out(out, overwrite)
    attrs = store.attrs
    fps, stride = int(attrs.get("fps", 20)), int(attrs.get("frame_stride", 1))
    cameras, size = list(attrs.get("cameras") or []), int(attrs.get("image_size", 0))
    missing = [c for c in cameras if f"image_{c}" not in store.frame_keys]
    if not cameras or missing:
        raise DimwamError(f"{sp} holds no images for cameras {missing or 'any'}; it cannot be exported as video")
    joints = list(attrs.get("action_labels") or [f"joint{i + 1}" for i in range(7)] + ["gripper"])
    successes = store.successes()
    episodes = [i for i in range(store.n_episodes) if include_failed or successes[i]]
    if not episodes:
        raise DimwamError(f"{sp} holds no successful episodes to export (pass --include-failed to export failures)")
    if on_plan:
        on_plan(len(episodes))

    tmp = out.parent / f".{out.name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)  # a killed export's leftover
    (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (tmp / "data" / "chunk-000").mkdir(parents=True)
    videos = {c: _Video(tmp / VIDEO_PATH.format(video_key=video_key(c), chunk_index=0, file_index=0), fps, size,
                        lossless) for c in cameras}
    writer = pq.ParquetWriter(tmp / DATA_PATH.format(chunk_index=0, file_index=0), _data_schema())
    tasks: dict[str, int] = {}
    rows: list[dict] = []
    low: dict[str, list[np.ndarray]] = {"observation.state": [], "action": [], "observation.image_step": [],
                                         "stage": [], "timestamp": [], "frame_index": [], "episode_index": [],
                                         "index": [], "task_index": []}
    pixels = {c: np.zeros((3, 256)) for c in cameras}  # pixel-value counts over every exported row
    seeds, infos, total = store.seeds(), store.infos(), 0
    try:
        for e, i in enumerate(episodes):
            ep, info = _episode_arrays(store, i, cameras), infos[i]
            n = len(ep["action"])
            task = info.get("instruction") or info.get("task") or "unknown"
            t_idx = tasks.setdefault(task, len(tasks))
            held = np.searchsorted(ep["frame_step"], np.arange(n), side="right") - 1  # latest frame at each step
            cols = {"observation.state": np.concatenate([ep["joint_pos"], ep["gripper_qpos"]], 1).astype(np.float32),
                    "action": ep["action"].astype(np.float32),
                    "observation.image_step": ep["frame_step"][held].astype(np.int64),
                    "stage": ep["stage"].astype(np.int64) if "stage" in ep else np.zeros(n, np.int64),
                    "timestamp": (np.arange(n) / fps).astype(np.float32), "frame_index": np.arange(n),
                    "episode_index": np.full(n, e), "index": total + np.arange(n), "task_index": np.full(n, t_idx)}
            writer.write_table(pa.table({k: (pa.FixedSizeListArray.from_arrays(v.reshape(-1), v.shape[1])
                                             if v.ndim == 2 else pa.array(v)) for k, v in cols.items()},
                                        schema=_data_schema()))
            row = {"episode_index": e, "tasks": [task], "length": n, "data/chunk_index": 0, "data/file_index": 0,
                   "dataset_from_index": total, "dataset_to_index": total + n}
            for c in cameras:
                frames = ep[f"image_{c}"]
                videos[c].write(frames[held])
                row.update({f"videos/{video_key(c)}/chunk_index": 0, f"videos/{video_key(c)}/file_index": 0,
                            f"videos/{video_key(c)}/from_timestamp": total / fps,
                            f"videos/{video_key(c)}/to_timestamp": (total + n) / fps})
                hist = _pixel_histogram(frames, held)
                row.update({f"stats/{video_key(c)}/{k}": v for k, v in _image_stats(hist, n).items()})
                pixels[c] += hist
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            for k, v in cols.items():
                low[k].append(v)
                row.update({f"stats/{k}/{s}": x for s, x in _stats(v.reshape(n, -1), axis=0).items()})
            row.update(_memory_columns(info, i, int(seeds[i]), bool(successes[i])))
            rows.append(row)
            total += n
            if on_episode:
                on_episode()
        writer.close()
        video_info = {c: videos[c].close() for c in cameras}
    except BaseException:
        writer.close()
        for v in videos.values():
            try:
                v.close()  # flushes the encoder (SVT-AV1 complains at a deinit without end of stream)
            except Exception:  # noqa: BLE001 - cleaning up after the error that matters
                pass
        shutil.rmtree(tmp, ignore_errors=True)
        raise

    pq.write_table(pa.Table.from_pylist(rows), tmp / EPISODES_PATH)
    _write_tasks(tmp / "meta" / "tasks.parquet", list(tasks))
    stats = {k: _stats(np.concatenate(v).reshape(total, -1), axis=0) for k, v in low.items()}
    stats.update({video_key(c): _image_stats(pixels[c], total) for c in cameras})
    (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=1))
    features = _features(cameras, size, joints, fps)
    for c in cameras:
        features[video_key(c)]["info"] = video_info[c]
    info_json = {
        "codebase_version": CODEBASE_VERSION, "robot_type": "panda", "total_episodes": len(episodes),
        "total_frames": total, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
        "features": features,
        # not read by LeRobot: where this came from and how its images meet the control rate (module docstring)
        "dimwam": {"source": str(sp.resolve()), "frame_stride": stride, "images": "held: the latest frame rendered "
                   f"at or before each step, refreshed every {stride} steps (observation.image_step)",
                   "tasks": attrs.get("tasks"), "env_config": attrs.get("env_config"),
                   "include_failed": include_failed, "lossless_video": lossless},
    }
    (tmp / "meta" / "info.json").write_text(json.dumps(info_json, indent=1))  # written last: the dataset is whole
    if out.exists():  # --overwrite: the old export goes only once the new one is complete
        old = out.parent / f".{out.name}.old"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
    size_bytes = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    return {"episodes": len(episodes), "rows": total, "tasks": len(tasks), "bytes": size_bytes,
            "seconds": time.monotonic() - t0, "out": str(out)}
