"""Damaged files are named, never read as data (issue 27): a missing or corrupt chunk of a step array, a frame
array and the latents is found by `verify`/`damage`, refused in one line by every read, and repaired in place
to the undamaged episodes (also across a SIGKILL at every write of a repair); stores from before the checksum
codec still open and get it by `add_checksums`. Tiny stores built with `EpisodeStore.create`; the real
commands on a collected dataset are in tests/test_collect.py."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pipeline.store as store_module
from pipeline.errors import StoreError
from pipeline.store import LATENT, EpisodeStore
from tests.test_store import ATTRS, append, make_episode

ROOT = Path(__file__).resolve().parents[1]
N = 6  # episodes; 10-22 steps each, so the step chunks (2048 rows) hold them all: shrink the chunks below


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of a few rows, so that one chunk covers a few episodes, as on a real dataset."""
    monkeypatch.setattr(store_module, "STEP_CHUNK", 32)
    monkeypatch.setattr(store_module, "FRAME_CHUNK", 8)


def latents(store: EpisodeStore) -> np.ndarray:
    """A derived frame array: a function of the frames, as `dimwam encode` writes (here their mean)."""
    img = store.read("image_head")
    return img.reshape(len(img), -1).mean(1, keepdims=True).astype(np.float32)


@pytest.fixture
def full(tmp_path, small_chunks) -> EpisodeStore:
    s = EpisodeStore.create(tmp_path / "out" / "dataset.zarr", ATTRS)
    for i in range(N):
        append(s, i)
    s.write_frame_array(LATENT, latents(s), {"encoder_id": "mean"})
    return s


def chunk_file(store: EpisodeStore, array: str, i: int) -> Path:
    arr = zarr_array(store, array)
    return store.path / array / arr.metadata.encode_chunk_key((i,) + (0,) * (arr.ndim - 1))


def zarr_array(store: EpisodeStore, array: str):
    return store.array(array[5:]) if array.startswith("data/") else store._arrays[array]


def flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def snapshot(store: EpisodeStore) -> dict:
    """Every committed row of every array, and the attrs: what a repair must restore exactly."""
    out = {k: store.read(k) for k in store.keys()}
    return {**out, "infos": store.infos(), "attrs": store.attrs}


def assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
        else:
            assert a[k] == b[k], k


def repair_in_place(store: EpisodeStore) -> list[int]:
    """What `dimwam collect --repair` does (pipeline/collect.py), with `make_episode` as the re-collection and the
    latents recomputed as `dimwam encode` would."""
    damaged = store.damage(deep=True)
    episodes = store.to_recollect(damaged)
    store.begin_repair(episodes, damaged)
    for i in sorted(episodes):
        store.rewrite_episode(i, *make_episode(i))
    store.rewrite_frame_rows(LATENT, store.stale(LATENT), lambda a, b: latents(store)[a:b])
    return sorted(episodes)


def test_new_stores_checksum_every_chunk_and_write_even_all_zero_chunks(full, tmp_path):
    assert full.unchecked_arrays == [] and full.damage(deep=True) == [] and full.verify() == []
    s = EpisodeStore.create(tmp_path / "zeros.zarr", ATTRS)
    steps, frames, info = make_episode(0)
    s.append_episode({k: np.zeros_like(v) for k, v in steps.items()}, frames, info)
    assert chunk_file(s, "data/action", 0).is_file()  # zarr would skip an all-fill chunk: then "missing" lies


CASES = [("data/action", 1), ("data/image_head", 2), (f"data/{LATENT}", 1)]  # step, frame, derived


@pytest.mark.parametrize("array,chunk", CASES)
@pytest.mark.parametrize("how", ["missing", "corrupt"])
def test_damage_is_found_refused_in_one_line_and_repaired(full, array, chunk, how):
    before = snapshot(full)
    f = chunk_file(full, array, chunk)
    f.unlink() if how == "missing" else flip_byte(f)
    s = EpisodeStore.open(full.path)
    a, b = s._episodes_of(array, chunk * zarr_array(s, array).chunks[0], (chunk + 1) * zarr_array(s, array).chunks[0])
    assert a < b or array == "data/action"  # the chunk covers several episodes
    # found: presence by a listing, corruption only by decoding (the crc32c codec)
    found = s.damage(deep=True)
    assert [(d.array, d.problem.split()[0], d.episodes) for d in found] == [(array, how, (a, b))]
    assert s.damage(deep=False) == (found if how == "missing" else [])
    assert s.verify(deep=True) == [s.refusal(found[0])]
    # refused, in one line naming the array, the episodes and the repair command; never zeros
    key = array[5:]
    for read in (lambda: s.read(key), lambda: s.episode(a)):
        with pytest.raises(StoreError) as err:
            read()
        msg = str(err.value)
        assert "\n" not in msg and array in msg and f"episodes {a}-{b}" in msg, msg
        assert f"dimwam collect --repair {s.path.parent}" in msg, msg
    with pytest.raises(StoreError, match="--repair") if how == "missing" else _no_raise():
        s.require_intact()  # what encode, train, audit and collect --resume call first (a listing)
    # the episodes on other chunks still read
    other = next(i for i in range(N) if i < a or i > b)
    assert np.array_equal(s.episode(other)["action"], make_episode(other)[0]["action"])
    # repaired: the latents only go stale (re-encoded), collected episodes are re-made
    s = EpisodeStore.open(full.path, mode="a")
    redone = repair_in_place(s)
    assert redone == ([] if array.endswith(LATENT) else list(range(a, b + 1)))
    s = EpisodeStore.open(full.path)
    assert s.verify(deep=True) == [] and s.repairing == [] and s.stale(LATENT) == []
    assert_same(snapshot(s), before)


class _no_raise:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_stale_latents_count_as_absent_until_reencoded(full):
    s = EpisodeStore.open(full.path, mode="a")
    s.begin_repair([3])
    assert s.repairing == [3] and s.stale(LATENT) == [3] and not s.has(LATENT)
    with pytest.raises(StoreError, match=r"episodes \[3\] are being repaired"):
        s.require_intact()
    with pytest.raises(StoreError, match="being repaired"):
        s.episode(3)
    s.rewrite_episode(3, *make_episode(3))
    assert not s.has(LATENT)  # the collected rows are back; the latents wait for `dimwam encode`
    s.rewrite_frame_rows(LATENT, [3], lambda a, b: latents(s)[a:b])
    assert s.has(LATENT) and s.attrs == full.attrs


def test_a_repair_that_comes_back_different_is_refused(full):
    s = EpisodeStore.open(full.path, mode="a")
    s.begin_repair([2])
    with pytest.raises(StoreError, match="did not replay the seed exactly"):
        s.rewrite_episode(2, *make_episode(3))  # another length: not this seed's episode
    assert s.repairing == [2]


KILL_SCRIPT = """
import os, signal, sys
sys.path.insert(0, {root!r})
from pipeline.store import EpisodeStore
from tests.test_integrity import repair_in_place
n, calls = int(sys.argv[1]), [0]
real = EpisodeStore._write_rows
def dying(self, name, start, values):
    calls[0] += 1
    if calls[0] == n:
        os.kill(os.getpid(), signal.SIGKILL)
    real(self, name, start, values)
EpisodeStore._write_rows = dying
repair_in_place(EpisodeStore.open(sys.argv[2], mode="a"))
print("done", calls[0])
"""


@pytest.mark.parametrize("every", [pytest.param(1, marks=pytest.mark.slow), 4])
def test_sigkill_at_every_write_of_a_repair_loses_nothing(full, tmp_path, every):
    """A repair killed at its n-th row write (every write, or every 4th in the fast run), then run again to the end,
    gives the undamaged store; until then the store says it is unfinished (or its latents are stale)."""
    before = snapshot(full)
    chunk_file(full, "data/action", 1).unlink()  # episodes 2-4 (see the chunk sizes above)
    script = tmp_path / "kill.py"
    script.write_text(KILL_SCRIPT.format(root=str(ROOT)))
    work, n, killed = tmp_path / "work", 1, 0
    while True:
        shutil.rmtree(work, ignore_errors=True)
        shutil.copytree(full.path.parent, work)
        p = subprocess.run([sys.executable, str(script), str(n), str(work / "dataset.zarr")], capture_output=True,
                           text=True, cwd=ROOT)
        if p.returncode == 0:  # the n-th write was never reached: every write has been tried
            break
        assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]
        killed += 1
        s = EpisodeStore.open(work / "dataset.zarr", mode="a")
        assert s.verify() != [] or s.stale(LATENT), n  # an unfinished repair never looks finished
        repair_in_place(s)
        s = EpisodeStore.open(work / "dataset.zarr")
        assert s.verify(deep=True) == [], (n, s.verify(deep=True))
        assert_same(snapshot(s), before)
        n += every
    assert killed * every > 20, p.stdout  # 3 episodes x 7 arrays, then the latents


def test_old_stores_without_checksums_open_and_get_them(tmp_path, monkeypatch, small_chunks):
    monkeypatch.setattr(store_module, "CODECS", {})  # what dimwam wrote before issue 27
    s = EpisodeStore.create(tmp_path / "old.zarr", ATTRS)
    for i in range(3):
        append(s, i)
    monkeypatch.undo()
    s = EpisodeStore.open(tmp_path / "old.zarr", mode="a")
    assert s.verify(deep=True) == [] and "data/action" in s.unchecked_arrays and "meta/info" in s.unchecked_arrays
    before = snapshot(s)
    append(s, 3)  # appending to an old store works as before
    assert s.add_checksums() and s.unchecked_arrays == []
    s = EpisodeStore.open(tmp_path / "old.zarr")
    assert s.unchecked_arrays == [] and s.verify(deep=True) == [] and s.n_episodes == 4
    after = {k: v[: before[k].shape[0]] if isinstance(v, np.ndarray) else v for k, v in snapshot(s).items()}
    after["infos"] = after["infos"][:3]
    assert_same(after, before)


def test_an_interrupted_checksum_swap_is_refused_then_finished(tmp_path, monkeypatch):
    monkeypatch.setattr(store_module, "CODECS", {})
    s = EpisodeStore.create(tmp_path / "old.zarr", ATTRS)
    append(s, 0)
    monkeypatch.undo()
    real = os.rename
    calls = []

    def die_after_moving_aside(src, dst):  # a crash between the two renames of the first swap
        real(src, dst)
        calls.append(dst)
        if str(dst).endswith(".old"):
            raise KeyboardInterrupt

    monkeypatch.setattr(store_module.os, "rename", die_after_moving_aside)
    with pytest.raises(KeyboardInterrupt):
        EpisodeStore.open(tmp_path / "old.zarr", mode="a").add_checksums()
    monkeypatch.undo()
    with pytest.raises(StoreError, match="checksum rewrite was interrupted.*--repair"):
        EpisodeStore.open(tmp_path / "old.zarr")
    s = EpisodeStore.open(tmp_path / "old.zarr", mode="a")  # finishes the swap
    assert s.verify(deep=True) == [] and s.add_checksums() and s.unchecked_arrays == []
    ep = EpisodeStore.open(tmp_path / "old.zarr").episode(0)
    assert np.array_equal(ep["action"], make_episode(0)[0]["action"])
    assert json.loads(json.dumps(ep["info"]))["seed"] == 1000


# -- the commands on a real collection (the `collected` fixture: one episode per task) -------------------


def _single_episode_chunk(store: EpisodeStore, array: str) -> tuple[int, int]:
    """(chunk, episode) for a chunk of `array` whose rows all belong to one episode."""
    arr = zarr_array(store, array)
    c = arr.chunks[0]
    for i in range(-(-store._committed_rows(array) // c)):
        a, b = store._episodes_of(array, i * c, min((i + 1) * c, store._committed_rows(array)))
        if a == b:
            return i, a
    raise AssertionError(f"no chunk of {array} lies within one episode")


def _same_collection(a: Path, b: Path) -> None:
    sa, sb = EpisodeStore.open(a / "dataset.zarr"), EpisodeStore.open(b / "dataset.zarr")
    assert_same(snapshot(sa), snapshot(sb))
    for bag in sorted((a / "bags").iterdir()):
        for f in sorted(bag.iterdir()):
            assert f.read_bytes() == (b / "bags" / bag.name / f.name).read_bytes(), f


def test_a_missing_chunk_is_refused_by_the_readers_of_a_collection(cli, user_error, collected_copy):
    (collected_copy / "dataset.zarr" / "data" / "action" / "c" / "0" / "0").unlink()
    proc = cli("info", collected_copy)
    assert proc.returncode == 1 and "data/action chunk c/0/0 is missing" in proc.stdout, proc.stdout
    for args in (("audit", collected_copy), ("encode", collected_copy, "--preset", "debug"),
                 ("collect", "--task", "all", "-n", 1, "--out", collected_copy, "--resume")):
        user_error(cli(*args), "data/action chunk c/0/0 is missing", f"dimwam collect --repair {collected_copy}")


def test_a_corrupt_chunk_and_a_truncated_bag_are_named_and_repaired(cli, collected, collected_copy):
    out = collected_copy
    store = EpisodeStore.open(out / "dataset.zarr")
    chunk, ep = _single_episode_chunk(store, "data/image_head")
    flip_byte(chunk_file(store, "data/image_head", chunk))
    bag = out / "bags" / store.infos()[ep]["bag"]
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    proc = cli("info", out)  # presence: the bag's missing summary shows, the flipped bit needs decoding
    assert proc.returncode == 1 and f"episode {ep}: bag {bag} is truncated" in proc.stdout, proc.stdout
    assert "image_head" not in proc.stdout
    proc = cli("info", out, "--deep")
    assert proc.returncode == 1 and f"data/image_head chunk c/{chunk}/0/0/0 is corrupt" in proc.stdout, proc.stdout
    assert f"(episode {ep})" in proc.stdout and "2 problem(s)" in proc.stdout
    proc = cli("collect", "--repair", out, "--workers", 0)
    assert proc.returncode == 0 and "1 episodes re-collected (1 with unchanged info)" in proc.stdout, proc.stderr
    proc = cli("info", out, "--deep")
    assert proc.returncode == 0 and "verify    ok" in proc.stdout, proc.stdout
    _same_collection(collected, out)  # bit-identical arrays, attrs and bags


@pytest.mark.parametrize("array", ["meta/seed", "meta/info"])
def test_a_damaged_commit_record_is_refused_and_not_repaired(full, array):
    """meta/* holds the seeds a repair would need: refused in one line (replay's training-seed guard reads
    meta/seed), and `--repair` says the dataset must be collected again."""
    chunk_file(full, array, 0).unlink()
    s = EpisodeStore.open(full.path)
    with pytest.raises(StoreError, match=f"{array} chunk c/0 is missing.*re-create the dataset") as err:
        s.seeds() if array == "meta/seed" else s.infos()
    assert "\n" not in str(err.value)
    assert s.to_recollect(s.damage()) == set()  # nothing to re-collect: pipeline.collect.repair refuses it
