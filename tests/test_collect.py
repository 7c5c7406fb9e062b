"""End-to-end tests of `dimwam collect` (issue 2): what it writes and how it survives being killed.

- bags: read back with `pipeline.bag.BagReader` (rosbags) and, independently, with the `mcap` reader and a
  hand-written CDR decoder: every topic is there, images are `jpeg` CompressedImages that decode to (H, W, 3),
  the episode metadata names task, seed, instruction, memory variable and success;
- the zarr dataset equals the bags (actions, joints, stages, frame times, images up to JPEG loss) and has one
  frame per `frame_stride` steps; `dimwam info --json` reports it;
- kill -9 of the whole collector mid-run, then `--resume`: exactly N episodes, no seed twice, the store
  verifies clean and every bag is complete; a worker that dies natively (os.abort) is replaced and its seed
  redone;
- the missing-EGL check names the apt packages to install.
"""
from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from pipeline import collect as collect_mod
from pipeline.bag import BagReader, bag_name, decode_array, decode_image, find_bags, image_topic
from pipeline.collect import BAGS_NAME, STORE_NAME, check_rendering
from pipeline.episode import stamp_ns
from pipeline.errors import DimwamError
from pipeline.store import EpisodeStore
from pipeline.tasks import TASK_NAMES, task_class
from pipeline.tasks.base import EnvConfig

from conftest import ROOT

DEFAULT = EnvConfig()
TOPIC_TYPES = {
    **{image_topic(c): "sensor_msgs/msg/CompressedImage" for c in DEFAULT.cameras},
    "/joint_states": "sensor_msgs/msg/JointState",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/action": "std_msgs/msg/Float64MultiArray",
    "/task/stage": "std_msgs/msg/String",
    "/task/stage_index": "std_msgs/msg/Int32",
    "/episode/info": "std_msgs/msg/String",
}
META_KEYS = ("task", "seed", "instruction", "memory_variable", "value", "evidence", "decision_step", "success",
             "outcome_details")


def _store(out):
    return EpisodeStore.open(out / STORE_NAME)


def _episodes(out):
    """(store, [(episode arrays + info, bag path)]) of a collection dir."""
    store = _store(out)
    return store, [(ep, out / BAGS_NAME / ep["info"]["bag"]) for ep in store]


# --- what collect wrote ------------------------------------------------------------------------------------

def test_collected_dataset_has_every_task_once(collected, cli):
    proc = cli("info", "--json", collected)
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert {"episodes", "frames", "tasks", "success_rate", "seeds"} <= set(s)
    assert s["episodes"] == len(TASK_NAMES) and s["tasks"] == {t: 1 for t in TASK_NAMES}
    assert s["seeds"] == [0] * len(TASK_NAMES) and s["success_rate"] == 1.0
    assert s["problems"] == []
    # each task's one episode (seed 0) under its answer, as `dimwam info` lists them
    assert s["answers"] == {t: {json.dumps(task_class(t).value_for_seed(0)): 1} for t in TASK_NAMES}
    assert s["balance"] is False
    store = _store(collected)
    assert s["frames"] == store.n_frames > 0
    a = store.attrs
    assert a["env_config"] == DEFAULT.to_dict() and a["cameras"] == list(DEFAULT.cameras)
    assert sorted(a["tasks"]) == sorted(TASK_NAMES)
    assert a["instructions"] == {t: task_class(t).instruction for t in TASK_NAMES}


def test_store_matches_bags(collected):
    store, episodes = _episodes(collected)
    assert len(episodes) == len(TASK_NAMES)
    for ep, bag_path in episodes:
        info, n = ep["info"], ep["info"]["n_steps"]
        bag = BagReader(bag_path)
        # one rendered frame every frame_stride control steps, starting at step 0
        assert info["n_frames"] == math.ceil(n / DEFAULT.frame_stride) == len(ep["frame_step"])
        np.testing.assert_array_equal(ep["frame_step"], np.arange(0, n, DEFAULT.frame_stride))
        for key in ("action", "joint_pos", "gripper_qpos", "stage"):
            assert len(ep[key]) == n, key
        actions = np.array([decode_array(m)[0] for _, _, m in bag.messages(["/action"])])
        labels = decode_array(next(m for _, _, m in bag.messages(["/action"])))[1]
        assert actions.shape == (n, 8) and len(labels) == 8
        np.testing.assert_array_equal(actions.astype(np.float32), ep["action"])  # the store keeps float32
        joints = np.array([m.position for _, _, m in bag.messages(["/joint_states"])])
        np.testing.assert_array_equal(joints[:, :7].astype(np.float32), ep["joint_pos"])
        np.testing.assert_array_equal(joints[:, 7:].astype(np.float32), ep["gripper_qpos"])
        stages = [m.data for _, _, m in bag.messages(["/task/stage_index"])]
        np.testing.assert_array_equal(stages, ep["stage"])
        for cam in DEFAULT.cameras:
            msgs = list(bag.messages([image_topic(cam)]))
            assert [t for _, t, _ in msgs] == [stamp_ns(int(k), DEFAULT.control_freq) for k in ep["frame_step"]]
            decoded = np.stack([decode_image(m) for _, _, m in msgs]).astype(np.int16)
            stored = ep[f"image_{cam}"]
            assert stored.shape == (len(msgs), DEFAULT.image_size, DEFAULT.image_size, 3)
            assert np.abs(decoded - stored).mean() < 6, f"{cam}: bag images differ from the store's beyond JPEG loss"
            assert stored.std() > 5  # a real scene, not a blank frame


def test_bags_via_rosbags(collected):
    for ep, bag_path in _episodes(collected)[1]:
        info = ep["info"]
        bag = BagReader(bag_path)
        assert {t: bag.topics[t].msgtype for t in TOPIC_TYPES if t in bag.topics} == TOPIC_TYPES
        assert bag.topics["/action"].count == bag.topics["/joint_states"].count == bag.topics["/tf"].count \
            == info["n_steps"]
        meta = bag.metadata
        for key in META_KEYS:
            assert meta[key] == info[key], key
        assert meta["instruction"] == task_class(meta["task"]).instruction
        assert meta["memory_variable"] == task_class(meta["task"]).memory_variable
        assert bag_path.name == bag_name(meta["task"], meta["seed"])
        final = json.loads(list(bag.messages(["/episode/info"]))[-1][2].data)  # what Foxglove shows
        assert final["success"] is info["success"] is True
        stage_msgs = [m.data for _, _, m in bag.messages(["/task/stage"])]
        assert stage_msgs[0] == task_class(meta["task"]).stage_names[0] and stage_msgs[-1] == "end:success"
        tf = next(m for _, _, m in bag.messages(["/tf"]))
        assert "eef" in {x.child_frame_id for x in tf.transforms}
        for _, _, msg in bag.messages([image_topic(DEFAULT.cameras[0])]):
            assert msg.format == "jpeg"
            assert decode_image(msg).shape == (DEFAULT.image_size, DEFAULT.image_size, 3)


def _cdr_compressed_image(raw: bytes) -> tuple[int, int, str, str, bytes]:
    """sensor_msgs/msg/CompressedImage from little-endian CDR, by hand: (sec, nanosec, frame_id, format, data)."""
    assert raw[:2] == b"\x00\x01", "not little-endian plain CDR"
    body, pos = raw[4:], 0

    def u32():
        nonlocal pos
        pos += -pos % 4  # CDR aligns primitives to their size, relative to the body
        (v,) = struct.unpack_from("<I", body, pos)
        pos += 4
        return v

    def string():
        nonlocal pos
        n = u32()
        s = body[pos:pos + n - 1].decode()  # the length counts the terminating NUL
        pos += n
        return s

    sec, nsec = u32(), u32()
    frame_id, fmt = string(), string()
    n = u32()
    return sec, nsec, frame_id, fmt, body[pos:pos + n]


def test_bags_via_mcap_reader(collected):
    """Independent of rosbags: the `mcap` library reads the channels, and CDR is decoded by hand."""
    for ep, bag_path in _episodes(collected)[1]:
        [mcap_file] = list(bag_path.glob("*.mcap"))
        with open(mcap_file, "rb") as f:
            reader = make_reader(f)
            assert reader.get_header().profile == "ros2"
            summary = reader.get_summary()
            schemas = {s.id: s.name for s in summary.schemas.values()}
            channels = {c.topic: c for c in summary.channels.values()}
            assert {t: schemas[channels[t].schema_id] for t in TOPIC_TYPES} == TOPIC_TYPES
            assert all(c.message_encoding == "cdr" for c in channels.values())
            counts = summary.statistics.channel_message_counts
            assert counts[channels["/action"].id] == ep["info"]["n_steps"]
            for cam in DEFAULT.cameras:
                images = list(reader.iter_messages(topics=[image_topic(cam)]))
                assert len(images) == ep["info"]["n_frames"]
                for _, _, msg in images:
                    sec, nsec, frame_id, fmt, data = _cdr_compressed_image(msg.data)
                    assert fmt == "jpeg" and frame_id == cam
                    assert sec * 10**9 + nsec == msg.log_time
                    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                    assert img is not None and img.shape == (DEFAULT.image_size, DEFAULT.image_size, 3)


# --- kill -9 and --resume; a worker that dies ------------------------------------------------------------

SMALL = ["--task", "press_button", "--cameras", "head", "--image-size", "32"]  # the cheapest renders


def _committed(store_path) -> int:
    try:
        return EpisodeStore.open(store_path).n_episodes
    except Exception:  # noqa: BLE001 - not created yet, or caught between two atomic writes
        return 0


def _check_complete(out, task, n):
    """Exactly seeds 0..n-1 of `task`, each once, the store verifies clean, every bag complete and matching."""
    store = _store(out)
    assert store.n_episodes == n
    seeds = store.seeds().tolist()
    assert sorted(seeds) == list(range(n)), f"seeds {seeds}"
    assert store.verify(out / BAGS_NAME) == []
    bags = find_bags(out / BAGS_NAME)
    assert sorted(p.name for p in bags) == sorted(bag_name(task, s) for s in range(n))
    assert sorted(p.name for p in (out / BAGS_NAME).iterdir() if not p.name.startswith(".")) == \
        sorted(p.name for p in bags), "leftover partial bags"
    for i, info in enumerate(store.infos()):
        bag = BagReader(out / BAGS_NAME / info["bag"])
        assert bag.metadata["seed"] == info["seed"] and bag.metadata["success"] == info["success"]
        assert bag.topics["/action"].count == store.step_slice(i).stop - store.step_slice(i).start
    return store


def test_kill_then_resume_reaches_exactly_n(tmp_path, cli):
    assert "press_button" in TASK_NAMES
    n, out = 4, tmp_path / "out"
    args = ["collect", *SMALL, "-n", n, "--out", out, "--workers", 1]
    with open(tmp_path / "stderr.txt", "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "stages", *map(str, args)], cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=err, start_new_session=True)  # own process group: kill it with its workers
        deadline = time.monotonic() + 900  # a loaded machine collects an episode in minutes
        while _committed(out / STORE_NAME) < 2 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, (tmp_path / "stderr.txt").read_text()[-2000:]
    store = _store(out)
    before = store.n_episodes
    assert 2 <= before < n, f"{before} episodes committed when killed; the test needs a kill mid-run"
    assert store.verify(out / BAGS_NAME) == []  # what was committed is intact, and its bags are complete
    kept = [store.episode(i) for i in range(before)]

    proc = cli(*args, "--resume")
    assert proc.returncode == 0, proc.stderr[-2000:]
    store = _check_complete(out, "press_button", n)
    for i, old in enumerate(kept):  # committed episodes are neither lost nor rewritten
        new = store.episode(i)
        assert new["info"]["seed"] == old["info"]["seed"]
        np.testing.assert_array_equal(new["action"], old["action"])
        np.testing.assert_array_equal(new["image_head"], old["image_head"])

    proc = cli(*args, "--resume")  # resuming a finished collection is a no-op
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert _store(out).n_episodes == n


@pytest.mark.slow  # the default tier's time budget (~10 min on 2 cores)
def test_worker_that_dies_natively_is_replaced(tmp_path, cli):
    """DIMWAM_TEST_CRASH_SEED makes the worker os.abort() once on that seed (pipeline/collect.py)."""
    n, out = 2, tmp_path / "out"
    proc = cli("collect", *SMALL, "-n", n, "--out", out, "--workers", 1, env={"DIMWAM_TEST_CRASH_SEED": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / BAGS_NAME / ".crashed_1").exists(), "the worker never crashed: the test tested nothing"
    _check_complete(out, "press_button", n)


# --- fail fast before rendering ---------------------------------------------------------------------------

def test_missing_egl_names_the_apt_packages(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setattr(collect_mod.ctypes.util, "find_library", lambda name: None)
    with pytest.raises(DimwamError) as exc:
        check_rendering()
    msg = str(exc.value)
    assert "\n" not in msg and "MUJOCO_GL=egl" in msg and "apt-get install" in msg
    for pkg in ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libgbm1"):
        assert pkg in msg
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    with pytest.raises(DimwamError, match="libosmesa6"):
        check_rendering()


def test_egl_present_passes(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    seen = []
    monkeypatch.setattr(collect_mod.ctypes.util, "find_library", lambda name: seen.append(name) or "libEGL.so.1")
    check_rendering()
    assert seen == ["EGL"]


SLOW_HANDLER = '''
import os, time

def slow(job, cache):
    with open(job, "w") as f:
        f.write(str(os.getpid()))
    time.sleep(120)
'''


def _alive(pid: int) -> bool:
    try:
        state = next(ln for ln in open(f"/proc/{pid}/status") if ln.startswith("State:"))
    except (FileNotFoundError, StopIteration):
        return False
    return " Z " not in state  # a zombie has exited


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_die_with_their_parent(tmp_path):
    """kill -9 of the parent alone (not its process group): its worker must not go on writing its episode,
    where a resumed run would redo the same seed into the same bag."""
    (tmp_path / "slowmod.py").write_text(SLOW_HANDLER)
    pidfile = tmp_path / "worker.pid"
    script = (f"import sys; sys.path.insert(0, {str(tmp_path)!r}); from pipeline.workers import run_jobs; "
              f"list(run_jobs('slowmod:slow', [(0, {str(pidfile)!r})], workers=1))")
    parent = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 60
        while not (pidfile.exists() and pidfile.read_text()) and time.monotonic() < deadline:
            time.sleep(0.1)
        worker = int(pidfile.read_text())
        assert _alive(worker)
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 10
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(worker), "the worker outlived its killed parent"
    finally:
        parent.kill()
