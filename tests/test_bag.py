"""Contract tests for pipeline/bag.py: the episode bag is a standard ROS 2 Humble rosbag2 (MCAP, zstd chunks)
that rosbags and the independent `mcap` reader both understand, and a failed write never looks complete."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from pipeline.bag import (
    INFO_TOPIC,
    BagReader,
    BagWriter,
    bag_name,
    bag_problem,
    decode_array,
    decode_image,
    encode_image,
    find_bags,
    is_complete_bag,
    memory_bank_topic,
    parse_memory_bank_topic,
    remove_stale_bag,
)
from pipeline.errors import BagError, DimwamError

H, W = 48, 64
N = 6  # messages per helper topic
DT = 50_000_000  # 20 Hz in ns
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
ACTION_LABELS = [f"q{i}" for i in range(1, 8)] + ["gripper"]
META = {"task": "put_back_block", "seed": np.int64(7), "instruction": "put the block back", "memory": {"mat": 2}}


def _image(k: int) -> np.ndarray:
    """Smooth (JPEG-friendly) image whose three channels differ, so a BGR/RGB swap shows."""
    y, x = np.mgrid[0:H, 0:W]
    return np.stack([x * 3 + k, y * 4, np.full_like(x, 200 - 10 * k)], axis=-1).clip(0, 255).astype(np.uint8)


def _write_episode(path):
    with BagWriter(path, META) as bag:
        for k in range(N):
            t = k * DT
            bag.write_image("head", t, _image(k))
            bag.write_image("front", t, _image(k), fmt="png")
            bag.write_joint_state(t, JOINTS, np.arange(7) * 0.1 + k, velocity=np.full(7, k))
            bag.write_tf(t, {"block": ([k, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0]), "eef": ([0, 0, 1], [0, 1, 0, 0])})
            bag.write_array("/action", t, np.arange(8) + k, labels=ACTION_LABELS)
            bag.write_array("/prediction/action", t, np.ones((4, 8)) * k, labels=ACTION_LABELS)
            bag.write_string("/task/stage", t, f"stage{k // 2}")
            bag.write_int("/task/stage_index", t, k // 2)
        bag.write_image("raw", 0, encode_image(_image(0), "png"), fmt="png")  # already-encoded bytes
        bag.update_metadata(success=True, decision_step=4)
    return path


@pytest.fixture(scope="module")
def bag_path(tmp_path_factory):
    return _write_episode(tmp_path_factory.mktemp("bags") / "ep_000007")


EXPECTED_TYPES = {
    INFO_TOPIC: ("std_msgs/msg/String", 2),
    "/camera/head/image/compressed": ("sensor_msgs/msg/CompressedImage", N),
    "/camera/front/image/compressed": ("sensor_msgs/msg/CompressedImage", N),
    "/camera/raw/image/compressed": ("sensor_msgs/msg/CompressedImage", 1),
    "/joint_states": ("sensor_msgs/msg/JointState", N),
    "/tf": ("tf2_msgs/msg/TFMessage", N),
    "/action": ("std_msgs/msg/Float64MultiArray", N),
    "/prediction/action": ("std_msgs/msg/Float64MultiArray", N),
    "/task/stage": ("std_msgs/msg/String", N),
    "/task/stage_index": ("std_msgs/msg/Int32", N),
}


def test_layout_is_a_rosbag2_directory(bag_path):
    assert sorted(p.name for p in bag_path.iterdir()) == ["ep_000007.mcap", "metadata.yaml"]
    assert not bag_path.with_name("ep_000007.partial").exists()
    assert is_complete_bag(bag_path) and find_bags(bag_path.parent) == [bag_path]


def test_rosbags_reads_topics_and_metadata(bag_path):
    r = BagReader(bag_path)
    assert {k: tuple(v) for k, v in r.topics.items()} == EXPECTED_TYPES
    want = {"task": "put_back_block", "seed": 7, "instruction": "put the block back", "memory": {"mat": 2},
            "success": True, "decision_step": 4}
    assert r.metadata == want
    infos = [(t, json.loads(m.data)) for _, t, m in r.messages([INFO_TOPIC])]
    assert [t for t, _ in infos] == [0, (N - 1) * DT]  # first and last timestamp
    assert "success" not in infos[0][1] and infos[1][1] == want  # final info carries the late keys
    assert r.start_ns == 0 and r.message_count == sum(c for _, c in EXPECTED_TYPES.values())


def test_images_round_trip(bag_path):
    r = BagReader(bag_path)
    for cam, fmt in [("head", "jpeg"), ("front", "png")]:
        msgs = list(r.messages([f"/camera/{cam}/image/compressed"]))
        assert [t for _, t, _ in msgs] == [k * DT for k in range(N)]
        for k, (_, t, m) in enumerate(msgs):
            assert m.format == fmt and m.header.frame_id == cam
            assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == t
            img = decode_image(m)
            assert img.shape == (H, W, 3) and img.dtype == np.uint8
            err = np.abs(img.astype(int) - _image(k).astype(int))
            if fmt == "png":
                assert err.max() == 0
            else:
                assert err.mean() < 2.0 and err.max() < 40  # JPEG q90 on a smooth image
    (_, _, raw), = r.messages(["/camera/raw/image/compressed"])
    assert raw.format == "png" and np.array_equal(decode_image(raw), _image(0))


def test_typed_messages_round_trip(bag_path):
    r = BagReader(bag_path)
    by_topic: dict[str, list] = {}
    for topic, _, m in r.messages():
        by_topic.setdefault(topic, []).append(m)
    js = by_topic["/joint_states"][3]
    assert list(js.name) == JOINTS
    np.testing.assert_allclose(js.position, np.arange(7) * 0.1 + 3)
    np.testing.assert_allclose(js.velocity, np.full(7, 3))
    tf = by_topic["/tf"][2].transforms
    assert [x.child_frame_id for x in tf] == ["block", "eef"] and tf[0].header.frame_id == "world"
    assert (tf[0].transform.translation.x, tf[1].transform.rotation.y) == (2.0, 1.0)
    values, labels = decode_array(by_topic["/action"][5])
    np.testing.assert_allclose(values, np.arange(8) + 5)
    assert labels == ACTION_LABELS
    pred, _ = decode_array(by_topic["/prediction/action"][2])
    assert pred.shape == (4, 8) and np.all(pred == 2)
    assert [m.data for m in by_topic["/task/stage"]] == [f"stage{k // 2}" for k in range(N)]
    assert [m.data for m in by_topic["/task/stage_index"]] == [k // 2 for k in range(N)]


def test_independent_mcap_reader(bag_path):
    with open(bag_path / "ep_000007.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.id: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == set(EXPECTED_TYPES)
        for topic, (msgtype, count) in EXPECTED_TYPES.items():
            ch = channels[topic]
            assert schemas[ch.schema_id].name == msgtype and schemas[ch.schema_id].encoding == "ros2msg"
            assert ch.message_encoding == "cdr"
            assert summary.statistics.channel_message_counts[ch.id] == count
        assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
        counted: dict[str, int] = {}
        for _, channel, _ in reader.iter_messages():
            counted[channel.topic] = counted.get(channel.topic, 0) + 1
    assert counted == {t: c for t, (_, c) in EXPECTED_TYPES.items()}


def test_exception_inside_with_leaves_nothing_complete(tmp_path):
    path = tmp_path / "ep_1"
    with pytest.raises(RuntimeError):
        with BagWriter(path, {"seed": 1}) as bag:
            bag.write_image("head", 0, _image(0))
            raise RuntimeError("simulator died")
    assert list(tmp_path.iterdir()) == []
    assert find_bags(tmp_path) == []


def test_killed_writer_leftover_is_refused_then_redone(tmp_path):
    # What a SIGKILL after rosbags' close but before our rename would leave: a complete bag inside .partial.
    leftover = _write_episode(tmp_path / "ep_2.partial" / "ep_2")
    assert not is_complete_bag(leftover) and find_bags(tmp_path) == []
    with pytest.raises(BagError, match="half-written"):
        BagReader(leftover)
    _write_episode(tmp_path / "ep_2")  # the collector redoes the seed under the same name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep_2"]
    assert BagReader(tmp_path / "ep_2").metadata["success"] is True


def test_reader_errors_are_one_line(tmp_path):
    (tmp_path / "not_a_bag").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 8}\n")
    for p, what in [(tmp_path / "missing", "no bag"), (tmp_path / "not_a_bag", "not a rosbag2"),
                    (tmp_path / "broken", "cannot read bag")]:
        with pytest.raises(DimwamError, match=what) as e:
            BagReader(p)
        assert "\n" not in str(e.value)


def test_writer_refuses_bad_input(tmp_path):
    with pytest.raises(BagError, match="already exists"):
        BagWriter(tmp_path)
    with pytest.raises(BagError, match="JSON"):
        BagWriter(tmp_path / "a", {"bad": object()})
    with BagWriter(tmp_path / "b") as bag:
        with pytest.raises(BagError, match="format"):
            bag.write_image("head", 0, _image(0), fmt="bmp")
        with pytest.raises(BagError, match="not 'jpeg'"):
            bag.write_image("head", 0, encode_image(_image(0), "png"), fmt="jpeg")
        with pytest.raises(BagError, match="uint8"):
            bag.write_image("head", 0, _image(0).astype(np.float32))
        bag.write_string("/task/stage", 0, "x")
        with pytest.raises(BagError, match="already carries"):
            bag.write_int("/task/stage", 0, 1)
    assert BagReader(tmp_path / "b").topics["/task/stage"].count == 1


def test_bag_names_and_stale_removal(tmp_path):
    assert bag_name("press_button", 1000003) == "press_button_1000003" and bag_name("t", 5) == "t_0000005"
    done = _write_episode(tmp_path / bag_name("t", 5))
    leftover = _write_episode(tmp_path / "t_0000006.partial" / "t_0000006")
    other = _write_episode(tmp_path / bag_name("t", 7))
    remove_stale_bag(done)
    remove_stale_bag(tmp_path / "t_0000006")  # only the .partial of it exists
    remove_stale_bag(tmp_path / "t_0000008")  # nothing there: nothing to do
    assert not leftover.exists() and sorted(p.name for p in tmp_path.iterdir()) == [other.name]


def test_memory_bank_topics_round_trip():
    assert memory_bank_topic(3, "mass") == "/memory/bank_3/mass"  # the contract: tests/test_replay.py, analysis
    assert parse_memory_bank_topic(memory_bank_topic(12, "valid")) == (12, "valid")
    for other in ("/memory/tokens", "/memory/bank_1/other", "/memory/bank_x/time", "/memory/bank_1/time/x"):
        assert parse_memory_bank_topic(other) is None


def test_a_truncated_or_short_bag_is_not_complete(tmp_path):
    """Issue 27: complete means the MCAP file ends with its footer and summary and has every topic metadata.yaml
    lists; `deep` also reads every message and checks the counts."""
    bag = _write_episode(tmp_path / "ep_3")
    assert bag_problem(bag, deep=True) is None
    mcap = bag / "ep_3.mcap"
    whole = mcap.read_bytes()
    mcap.write_bytes(whole[: len(whole) // 2])
    assert "truncated" in bag_problem(bag) and not is_complete_bag(bag) and find_bags(tmp_path) == []
    mcap.write_bytes(whole)
    meta = bag / "metadata.yaml"
    text = meta.read_text()
    meta.write_text(text.replace(f"message_count: {N}\n", f"message_count: {N + 1}\n", 1))
    assert bag_problem(bag) is None  # the counts need reading every message
    assert "metadata.yaml counts" in bag_problem(bag, deep=True)
