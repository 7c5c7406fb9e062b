"""Contract tests for pipeline/store.py: round trip, invariants, schema checks, and crash safety (a crash at
every single write of an append, and a real SIGKILL of a process appending in a loop)."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from pipeline.bag import BagWriter
from pipeline.errors import DimwamError, StoreError
from pipeline.store import SCHEMA_VERSION, EpisodeStore

ROOT = Path(__file__).resolve().parents[1]
ATTRS = {"tasks": ["put_back_block", "press_button"], "cameras": ["head"], "fps": 20, "frame_stride": 3,
         "image_size": [16, 16]}


def make_episode(i: int, img: int = 16):
    """Deterministic contents of episode i (the SIGKILL test's child and parent both call this)."""
    rng = np.random.default_rng(i)
    n_steps = 10 + (7 * i) % 13
    frame_step = np.arange(0, n_steps, 3, dtype=np.int32)
    steps = {
        "joint_pos": rng.standard_normal((n_steps, 7)).astype(np.float32),
        "action": rng.standard_normal((n_steps, 8)).astype(np.float32),
        "stage": (np.arange(n_steps) * 3 // n_steps).astype(np.int16),
    }
    frames = {
        "image_head": rng.integers(0, 256, (len(frame_step), img, img, 3), dtype=np.uint8),
        "frame_step": frame_step,
    }
    info = {"seed": np.int64(1000 + i), "success": bool(i % 3), "task": ATTRS["tasks"][i % 2],
            "memory": {"variable": "mat", "value": i % 4}, "evidence_steps": [0, 4], "bag": f"ep_{i:06d}"}
    return steps, frames, info


def append(store: EpisodeStore, i: int) -> int:
    return store.append_episode(*make_episode(i))


def assert_episode_equals(store: EpisodeStore, i: int) -> None:
    steps, frames, info = make_episode(i)
    ep = store.episode(i)
    assert set(ep) == set(steps) | set(frames) | {"info"}
    for k, v in {**steps, **frames}.items():
        assert ep[k].dtype == v.dtype and np.array_equal(ep[k], v), k
    assert ep["info"] == {**json.loads(json.dumps(info, default=int)),
                          "n_steps": len(steps["action"]), "n_frames": len(frames["frame_step"])}


def assert_consistent(store: EpisodeStore, n: int) -> None:
    assert store.n_episodes == n and store.verify() == []
    assert store.n_steps == sum(len(make_episode(i)[0]["action"]) for i in range(n))
    assert store.n_frames == sum(len(make_episode(i)[1]["frame_step"]) for i in range(n))
    for i in range(n):
        assert_episode_equals(store, i)


@pytest.fixture
def store(tmp_path):
    return EpisodeStore.create(tmp_path / "ds.zarr", ATTRS)


# -- round trip and invariants -----------------------------------------------------------------------


def test_round_trip_and_reopen(store):
    assert [append(store, i) for i in range(4)] == [0, 1, 2, 3]
    ro = EpisodeStore.open(store.path)
    assert_consistent(ro, 4)
    assert ro.keys("step") == ["action", "joint_pos", "stage"]
    assert ro.keys("frame") == ["frame_step", "image_head"]
    assert ro.attrs["schema_version"] == SCHEMA_VERSION and ro.attrs["fps"] == 20
    assert ro.seeds().tolist() == [1000, 1001, 1002, 1003] and ro.successes().tolist() == [False, True, True, False]
    assert [x["task"] for x in ro.infos()] == ["put_back_block", "press_button"] * 2
    s2, f2 = ro.step_slice(2), ro.frame_slice(2)
    assert s2.stop - s2.start == len(make_episode(2)[0]["action"]) and s2.start == ro.step_slice(1).stop
    np.testing.assert_array_equal(ro.read("action", s2.start, s2.stop), make_episode(2)[0]["action"])
    np.testing.assert_array_equal(ro.array("image_head")[f2], make_episode(2)[1]["image_head"])
    assert ro.array("image_head").chunks[0] == 64 and ro.array("image_head").shape[0] == ro.n_frames
    assert ro.episode(-1)["info"]["seed"] == 1003
    with pytest.raises(IndexError):
        ro.episode(4)
    s = ro.summary()
    assert (s["episodes"], s["steps"], s["frames"]) == (4, ro.n_steps, ro.n_frames)
    assert s["tasks"] == {"put_back_block": 2, "press_button": 2} and s["success_rate"] == 0.5
    assert s["cameras"] == ["head"] and s["has_latents"] is False and s["encoder_id"] is None
    assert s["problems"] == [] and s["seeds"] == [1000, 1001, 1002, 1003]


def test_reopen_for_append_and_commit_record(store):
    append(store, 0)
    st = EpisodeStore.open(store.path, mode="a")
    append(st, 1)
    ends = zarr.open_group(store.path, mode="r")["meta/episode_ends"][:]
    lens = [len(make_episode(i)[0]["action"]) for i in range(2)]
    assert ends.tolist() == np.cumsum(lens).tolist()
    assert_consistent(EpisodeStore.open(store.path), 2)


def test_verify_catches_broken_invariants(store):
    for i in range(3):
        append(store, i)
    g = zarr.open_group(store.path, mode="r+")
    g["meta/seed"][1] = 5
    assert any("seed/success disagree" in p for p in EpisodeStore.open(store.path).verify())
    g["meta/seed"][1] = 1001
    fs = g["data/frame_step"]
    fs[0] = 99  # beyond episode 0's length
    assert any("frame_step outside" in p for p in EpisodeStore.open(store.path).verify())
    fs[0] = 0
    g["meta/episode_ends"][1] = g["meta/episode_ends"][0]  # not increasing
    assert any("strictly increasing" in p for p in EpisodeStore.open(store.path).verify())


def test_verify_with_bags_dir(store, tmp_path):
    for i in range(3):
        append(store, i)
    bags = tmp_path / "bags"
    for i in (0, 2):
        with BagWriter(bags / f"ep_{i:06d}", {"seed": 1000 + i}) as bag:
            bag.write_string("/task/stage", 0, "reach")
    (bags / "ep_000001.partial" / "ep_000001").mkdir(parents=True)  # a half-written bag does not count
    problems = store.verify(bags_dir=bags)
    assert len(problems) == 1 and "episode 1" in problems[0]
    assert store.summary(bags_dir=bags)["problems"] == problems


# -- refusals: one line, what and what to do -----------------------------------------------------------


def _one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert msg and "\n" not in msg and isinstance(excinfo.value, DimwamError)
    return msg


def test_create_refuses_existing_non_empty(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("hi")
    with pytest.raises(StoreError) as e:
        EpisodeStore.create(tmp_path / "x", ATTRS)
    assert "not empty" in _one_line(e)
    with pytest.raises(StoreError, match="reserved"):
        EpisodeStore.create(tmp_path / "y", {"schema_version": 7})
    (tmp_path / "empty").mkdir()
    empty = EpisodeStore.create(tmp_path / "empty", ATTRS)
    s = EpisodeStore.open(empty.path).summary()
    assert (s["episodes"], s["steps"], s["frames"], s["success_rate"], s["problems"]) == (0, 0, 0, None, [])


def test_open_refuses_what_is_not_a_current_dimwam_store(tmp_path, store):
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "zarr.json").write_text("{not json")
    plain = tmp_path / "plain.zarr"
    zarr.open_group(plain, mode="w").attrs["hello"] = 1
    (tmp_path / "nozarr").mkdir()
    cases = [(tmp_path / "missing", "no dataset"), (tmp_path / "nozarr", "no zarr.json"),
             (garbage, "not a readable zarr"), (plain, "not a dimwam dataset")]
    for path, what in cases:
        with pytest.raises(StoreError) as e:
            EpisodeStore.open(path)
        assert what in _one_line(e)
    zarr.open_group(store.path, mode="r+").attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(StoreError) as e:
        EpisodeStore.open(store.path)
    assert "upgrade dimwam" in _one_line(e)


def test_append_validation(store):
    append(store, 0)
    steps, frames, info = make_episode(1)
    bad = [
        (({**steps, "extra": steps["stage"]}, frames, info), "keys differ"),
        (({**steps, "action": steps["action"].astype(np.float64)}, frames, info), "cast/reshape"),
        (({**steps, "action": steps["action"][:, :7]}, frames, info), "cast/reshape"),
        (({**steps, "stage": steps["stage"][:-1]}, frames, info), "share one length"),
        ((steps, {"image_head": frames["image_head"]}, info), "frame_step"),
        ((steps, {**frames, "frame_step": frames["frame_step"] + 100}, info), "increase strictly"),
        ((steps, frames, {**info, "seed": None}), "'seed'"),
        ((steps, frames, {**info, "success": 1}), "'success'"),
        ((steps, frames, {**info, "n_steps": 3}), "n_steps"),
        ((steps, frames, {**info, "obj": object()}), "JSON"),
    ]
    for args, what in bad:
        with pytest.raises(StoreError, match=what) as e:
            store.append_episode(*args)
        _one_line(e)
    with pytest.raises(StoreError, match="read-only") as e:
        append(EpisodeStore.open(store.path), 1)
    assert_consistent(EpisodeStore.open(store.path), 1)  # refused appends wrote nothing that counts


def test_declared_keys_are_enforced(tmp_path):
    st = EpisodeStore.create(tmp_path / "d", ATTRS, step_keys=["action", "joint_pos", "stage"],
                             frame_keys=["image_head", "frame_step"])
    steps, frames, info = make_episode(0)
    with pytest.raises(StoreError, match="keys differ"):
        st.append_episode({"action": steps["action"]}, frames, info)
    assert st.append_episode(steps, frames, info) == 0


# -- crash safety ----------------------------------------------------------------------------------------


class Crash(Exception):
    pass


WRITES_PER_APPEND = 3 + 2 + 3 + 2  # step arrays, frame arrays, seed/success/info, frame_ends/episode_ends


@pytest.mark.parametrize("committed", [0, 1])
def test_crash_at_every_write_leaves_committed_episodes_intact(tmp_path, monkeypatch, committed):
    real = EpisodeStore._append_rows
    for k in range(WRITES_PER_APPEND):
        for half in ("before_resize", "after_resize"):  # the kill lands before, or between shape and chunks
            path = tmp_path / f"ds_{k}_{half}"
            st = EpisodeStore.create(path, ATTRS)
            for i in range(committed):
                append(st, i)
            calls = []

            def crashing(self, name, arr, start, values, _k=k, _half=half):
                calls.append(name)
                if len(calls) - 1 == _k:
                    if _half == "after_resize":
                        arr.resize((start + len(values), *arr.shape[1:]))
                    raise Crash(name)
                real(self, name, arr, start, values)

            monkeypatch.setattr(EpisodeStore, "_append_rows", crashing)
            with pytest.raises(Crash):
                append(st, committed)
            monkeypatch.setattr(EpisodeStore, "_append_rows", real)
            assert calls[-1] == "meta/episode_ends" or k < WRITES_PER_APPEND - 1
            reopened = EpisodeStore.open(path, mode="a")
            assert_consistent(reopened, committed)
            append(reopened, committed)  # the next append overwrites the leftovers
            assert_consistent(EpisodeStore.open(path), committed + 1)
    assert calls[-1] == "meta/episode_ends"  # episode_ends really is the last write


def test_interrupted_encode_counts_as_absent(store):
    for i in range(3):
        append(store, i)
    n = store.n_frames

    def chunks(fail_after=None):
        for j, s in enumerate(range(0, n, 5)):
            if j == fail_after:
                raise Crash("encoder died")
            yield np.full((min(5, n - s), 4, 2, 2), s, dtype=np.float32)

    with pytest.raises(Crash):
        store.write_frame_array("latent", chunks(fail_after=2), {"encoder_id": "vae-1"})
    ro = EpisodeStore.open(store.path)
    assert not ro.has("latent") and "encoder_id" not in ro.attrs and "latent" not in ro.keys("frame")
    with pytest.raises(StoreError, match="rows for"):
        store.write_frame_array("latent", np.zeros((n - 1, 4, 2, 2), np.float32), {"encoder_id": "vae-1"})
    assert not EpisodeStore.open(store.path).has("latent")

    store.write_frame_array("latent", chunks(), {"encoder_id": "vae-1"})
    ro = EpisodeStore.open(store.path)
    assert ro.has("latent") and ro.attrs["encoder_id"] == "vae-1" and ro.summary()["has_latents"]
    lat = ro.episode(1)["latent"]
    assert lat.shape == (len(make_episode(1)[1]["frame_step"]), 4, 2, 2)
    np.testing.assert_array_equal(ro.read("latent")[:, 0, 0, 0], np.repeat(np.arange(0, n, 5), 5)[:n])
    with pytest.raises(StoreError, match="collected data"):
        store.write_frame_array("image_head", np.zeros((n, 16, 16, 3), np.uint8))

    append(store, 3)  # new frames without latents: the latents no longer cover the store
    ro = EpisodeStore.open(store.path)
    assert not ro.has("latent") and ro.summary()["encoder_id"] is None
    assert any("re-run `dimwam encode`" in p for p in ro.verify())
    store.write_frame_array("latent", np.ones((store.n_frames, 4, 2, 2), np.float32), {"encoder_id": "vae-2"})
    assert EpisodeStore.open(store.path).verify() == []
    steps, frames, info = make_episode(4)  # an append may also carry the derived array
    store.append_episode(steps, {**frames, "latent": np.ones((len(frames["frame_step"]), 4, 2, 2), np.float32)}, info)
    assert EpisodeStore.open(store.path).has("latent")


def _append_forever(path: str) -> None:
    """Child process of the SIGKILL test: append deterministic episodes until killed."""
    st = EpisodeStore.open(path, mode="a")
    print("ready", flush=True)
    while True:
        append(st, st.n_episodes)


def test_sigkill_while_appending(tmp_path):
    path = tmp_path / "ds.zarr"
    append(EpisodeStore.create(path, ATTRS), 0)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    seed = random.randrange(2**32)
    rng = random.Random(seed)
    n_before = 1
    for _ in range(3):
        child = subprocess.Popen([sys.executable, __file__, str(path)], stdout=subprocess.PIPE, env=env, cwd=ROOT)
        try:
            assert child.stdout.readline().strip() == b"ready"
            time.sleep(rng.uniform(0.05, 0.4))
        finally:
            child.send_signal(signal.SIGKILL)
            child.wait()
        assert child.returncode == -signal.SIGKILL
        st = EpisodeStore.open(path)
        assert st.n_episodes >= n_before, f"random seed {seed}"
        assert_consistent(st, st.n_episodes)
        n_before = st.n_episodes
    st = EpisodeStore.open(path, mode="a")
    append(st, n_before)
    assert_consistent(EpisodeStore.open(path), n_before + 1)
    assert n_before > 1  # the child did get episodes in


if __name__ == "__main__":
    _append_forever(sys.argv[1])
