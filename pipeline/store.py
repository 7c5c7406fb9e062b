"""The episode dataset: the one owner of the zarr v3 store format (docs/design.md, "Data").

Layout (time-major, as diffusion_policy's replay buffer, with two time bases because images are rendered
only every `frame_stride` control steps):

    /                     attrs: format="dimwam-episodes", schema_version=1, + creator's attrs
                                 (tasks, env config, cameras, fps, frame_stride, image size, encoder_id, ...)
    data/<step key>       (S, ...)  step-rate, all episodes concatenated       attrs: time_base="step"
    data/<frame key>      (F, ...)  frame-rate, all episodes concatenated      attrs: time_base="frame"
    data/frame_step       (F,) i32  step index, within its episode, of each frame
    meta/episode_ends     (E,) i64  cumulative step counts   <- the commit record
    meta/frame_ends       (E,) i64  cumulative frame counts
    meta/seed             (E,) i64
    meta/success          (E,) bool
    meta/info             (E,) str  one JSON object per episode (whatever the collector passes)

Crash safety. The number of committed episodes is `len(meta/episode_ends)`; readers use only that many
entries of every meta array and only rows up to the ends. `append_episode` first truncates every array to
its committed length (rows past the ends are leftovers of a crash), appends the data arrays, then seed,
success, info, then frame_ends, and episode_ends LAST. zarr's local store writes every chunk and metadata
file atomically (temp file + rename), so a kill -9 at any moment leaves the committed episodes intact.
Appending one row is two writes (the shape in zarr.json, then the chunk), so a kill between them leaves
a trailing entry that reads as the fill value: ends use fill_value -1, and a trailing -1 is not committed.

Derived frame arrays (`latent`, written by `dimwam encode`) are written whole by `write_frame_array`, and
only then listed in the root attribute `derived` together with their attrs (e.g. `encoder_id`), in one
atomic attrs write: a crash mid-encode leaves no encoder_id and the latents count as absent.

Integrity (issue 27; docs/design.md, "Data"). Every array is written with the crc32c codec after zstd and with
every chunk stored, even an all-fill one, so a missing chunk file or a flipped bit is damage, never data: each
read checks that its chunks exist and refuses (StoreError, one line naming the array, the chunk, its episodes
and `dimwam collect --repair`) a missing or undecodable one; `damage()` lists them all (`deep`: by decoding).
A repair rewrites episodes in place under a journal (root attr `repairing`, listed while unfinished) and marks
derived arrays `stale` for them (in `derived`); readers refuse journaled rows. Stores written before the
checksums keep their codecs (`unchecked_arrays`) until `add_checksums` rewrites them.

Single writer: one process appends at a time (the collector's parent); any number may read.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, NamedTuple

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from pipeline.jsonio import json_default
from pipeline.errors import StoreError

SCHEMA_VERSION = 1
FORMAT = "dimwam-episodes"
STEP, FRAME = "step", "frame"  # the two time bases
FRAME_STEP = "frame_step"  # frame key linking the time bases
LATENT = "latent"  # the derived frame key `dimwam encode` writes
RESERVED_ATTRS = ("format", "schema_version", "derived", "expected_keys", "repairing")

STEP_CHUNK = 2048  # rows; step arrays are a few floats wide (~60 KB per chunk for joint_pos)
FRAME_CHUNK = 64  # rows; ~3 MB raw per chunk for one 128x128 RGB camera
META_CHUNK = 256  # episodes; appending rewrites the last chunk, and info JSONs are ~1 KB each
_KEY_RE = re.compile(r"^[A-Za-z0-9_]+$")
_META = ("seed", "success", "info")
# Every array's chunks end in a CRC-32C of their compressed bytes (zarr v3's `crc32c` codec), so a flipped byte
# fails on read instead of decoding to other numbers; zstd level 0 is zarr's default, as before the checksums.
CODECS = {"compressors": (ZstdCodec(level=0), Crc32cCodec())}
# zarr skips writing a chunk that is all fill value and reads a missing one as fill; here every chunk is
# written, so a missing chunk file is damage, never data.
_ZARR_CONFIG = {"array.write_empty_chunks": True}


class Damage(NamedTuple):
    """One chunk the committed rows need that is missing or does not decode."""

    array: str  # "data/action", "meta/seed", ...
    chunk: str  # its key inside the array, e.g. "c/3/0"
    problem: str  # "missing" or "corrupt (<the decoder's complaint>)"
    episodes: tuple[int, int]  # first and last committed episode with rows in it
    derived: bool  # in a derived array (latents): recomputed by `dimwam encode`, not re-collected

    @property
    def covered(self) -> range:
        return range(self.episodes[0], self.episodes[1] + 1)


_json_default = json_default


def _jsonable(d: Mapping[str, Any], what: str) -> dict[str, Any]:
    try:
        return json.loads(json.dumps(dict(d), default=_json_default))
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{what} is not JSON-serialisable ({exc}); pass plain numbers, strings, lists, dicts") from None


def _unswapped(path: Path, rewrite: Path) -> list[str]:
    """Arrays an interrupted `add_checksums` moved aside before renaming their finished copy into place."""
    names = (f"{m.parent.parent.name}/{m.parent.name}" for m in sorted(rewrite.glob("*/*/.complete")))
    return [n for n in names if not (path / n).exists()]


def _finish_swaps(path: Path, rewrite: Path) -> None:
    """Complete the array swaps of an `add_checksums` a crash interrupted: a finished copy whose original was
    already moved aside goes into place; everything else there is a leftover (the rerun copies it again)."""
    for name in _unswapped(path, rewrite):
        os.rename(rewrite / name, path / name)
        (path / name / ".complete").unlink()
    shutil.rmtree(rewrite)


class EpisodeStore:
    """A dimwam episode dataset. Build with `EpisodeStore.create(...)` or `EpisodeStore.open(...)`."""

    # -- construction --------------------------------------------------------------------------------

    def __init__(self, group: zarr.Group, path: Path, mode: str) -> None:
        """Private: use `create` or `open`, which check the invariants."""
        self._g = group
        self.path = path
        self.mode = mode
        self._arrays: dict[str, zarr.Array] = {}
        with zarr.config.set(_ZARR_CONFIG):  # the arrays opened here write every chunk (see _ZARR_CONFIG)
            self._load()

    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        attrs: Mapping[str, Any] | None = None,
        *,
        step_keys: Iterable[str] | None = None,
        frame_keys: Iterable[str] | None = None,
    ) -> "EpisodeStore":
        """Create an empty store (refuses an existing non-empty path). `step_keys`/`frame_keys`, if given,
        are the exact keys every `append_episode` must supply (otherwise the first episode fixes them)."""
        p = Path(path)
        if p.exists() and (not p.is_dir() or any(p.iterdir())):
            raise StoreError(f"{p} already exists and is not empty; choose a new path or delete it")
        user = _jsonable(attrs or {}, "store attrs")
        if clash := [k for k in RESERVED_ATTRS if k in user]:
            raise StoreError(f"store attrs {clash} are reserved by the store; rename them")
        expected = None
        if step_keys is not None or frame_keys is not None:
            expected = {STEP: sorted(step_keys or []), FRAME: sorted(frame_keys or [])}
            for k in expected[STEP] + expected[FRAME]:
                cls._check_key(k)
        with zarr.config.set(_ZARR_CONFIG):
            g = zarr.open_group(p, mode="w", zarr_format=3)
            meta = g.create_group("meta")
            g.create_group("data")
            for name in ("episode_ends", "frame_ends"):
                meta.create_array(name, shape=(0,), dtype="i8", chunks=(META_CHUNK,), fill_value=-1, **CODECS)
            meta.create_array("seed", shape=(0,), dtype="i8", chunks=(META_CHUNK,), fill_value=-1, **CODECS)
            meta.create_array("success", shape=(0,), dtype=bool, chunks=(META_CHUNK,), fill_value=False, **CODECS)
            meta.create_array("info", shape=(0,), dtype=str, chunks=(META_CHUNK,), **CODECS)
        # schema_version last: a crash during create leaves something `open` refuses, not a broken dataset.
        g.attrs.put({**user, "format": FORMAT, "schema_version": SCHEMA_VERSION, "derived": {},
                     "expected_keys": expected})
        return cls(g, p, "a")

    @classmethod
    def open(cls, path: str | os.PathLike, mode: str = "r") -> "EpisodeStore":
        """Open an existing store, read-only ("r") or for appending ("a")."""
        if mode not in ("r", "a"):
            raise StoreError(f"mode {mode!r} is not supported; use 'r' (read) or 'a' (append)")
        p = Path(path)
        if not p.exists():
            raise StoreError(f"no dataset at {p}; run `dimwam collect` to create one, or check the path")
        if not (p / "zarr.json").is_file():
            raise StoreError(f"{p} is not a zarr v3 store (no zarr.json); point at a dataset made by `dimwam collect`")
        if (rewrite := p.with_name(f".{p.name}.rewrite")).exists():
            if mode == "a":
                _finish_swaps(p, rewrite)
            elif _unswapped(p, rewrite):
                raise StoreError(f"{p}: a checksum rewrite was interrupted with {_unswapped(p, rewrite)[0]} moved "
                                 f"aside; run `dimwam collect --repair {p.parent}` to finish it")
        try:
            with zarr.config.set(_ZARR_CONFIG):
                g = zarr.open_group(p, mode="r" if mode == "r" else "r+", zarr_format=3)
            attrs = dict(g.attrs)
        except Exception as exc:  # noqa: BLE001 - zarr raises many types for a damaged store
            raise StoreError(f"{p} is not a readable zarr v3 group ({type(exc).__name__}: {exc})".replace("\n", " ")) from None
        version = attrs.get("schema_version")
        if attrs.get("format") != FORMAT or not isinstance(version, int):
            raise StoreError(f"{p} is not a dimwam dataset (no format/schema_version attrs); if a `create` crashed, delete it and re-run `dimwam collect`")
        if version > SCHEMA_VERSION:
            raise StoreError(f"{p} has schema_version {version}, this dimwam reads up to {SCHEMA_VERSION}; upgrade dimwam")
        if version < 1:
            raise StoreError(f"{p} has an invalid schema_version {version}; re-create it with `dimwam collect`")
        missing = [f"meta/{n}" for n in ("episode_ends", "frame_ends", *_META) if f"meta/{n}" not in g]
        if missing or "data" not in g:
            raise StoreError(f"{p} lacks {missing or ['data']}; the dataset is damaged, re-create it with `dimwam collect`")
        try:
            return cls(g, p, mode)
        except StoreError:
            raise
        except Exception as exc:  # noqa: BLE001 - a junk chunk in the commit record fails inside zarr's codecs
            raise StoreError(f"{p} is damaged: its commit record (meta/episode_ends, meta/frame_ends) cannot be read "
                             f"({type(exc).__name__}: {exc}); re-create it with `dimwam collect`".replace("\n", " ")) from None

    def _load(self) -> None:
        """Read the commit record and index the data arrays."""
        self._arrays = {f"meta/{n}": self._g[f"meta/{n}"] for n in ("episode_ends", "frame_ends", *_META)}
        self._time_base: dict[str, str] = {}
        for key, arr in self._g["data"].arrays():
            tb = arr.attrs.get("time_base")
            if tb not in (STEP, FRAME):
                raise StoreError(f"{self.path}: data/{key} has no valid time_base attr; the dataset is damaged, re-create it")
            self._arrays[f"data/{key}"] = arr
            self._time_base[key] = tb
        self._ends = self._frame_ends = np.zeros(0, np.int64)  # until read: chunk checks below need them
        self._repairing = set(self._g.attrs.get("repairing") or [])
        n, c = self._arrays["meta/episode_ends"].shape[0], self._arrays["meta/episode_ends"].chunks[0]
        if n and (n - 1) % c == 0 and self._chunk_damage("meta/episode_ends", (n - 1) // c, False):
            n -= 1  # a kill between the resize and the write of a commit entry that starts a new chunk
        ends = self._rows("meta/episode_ends", 0, n)
        if n and ends[-1] < 0:  # a kill between the resize and the write of the commit entry
            n -= 1
        self._ends = np.asarray(ends[:n], dtype=np.int64)
        self._frame_ends = np.asarray(self._rows("meta/frame_ends", 0, n), dtype=np.int64)

    @staticmethod
    def _check_key(key: str) -> None:
        if not isinstance(key, str) or not _KEY_RE.match(key) or key == "info":
            raise StoreError(f"bad array key {key!r}; use letters, digits and underscores (and not 'info')")

    def _require_writable(self) -> None:
        if self.mode != "a":
            raise StoreError(f"{self.path} is open read-only; open it with mode='a' to write")

    # -- sizes and attributes ------------------------------------------------------------------------

    @property
    def n_episodes(self) -> int:
        return len(self._ends)

    @property
    def n_steps(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    @property
    def n_frames(self) -> int:
        return int(self._frame_ends[-1]) if len(self._frame_ends) else 0

    def __len__(self) -> int:
        return self.n_episodes

    @property
    def attrs(self) -> dict[str, Any]:
        """Root attributes (a copy); includes schema_version and the creator's configuration."""
        return dict(self._g.attrs)

    @property
    def step_keys(self) -> list[str]:
        return sorted(k for k, tb in self._time_base.items() if tb == STEP)

    @property
    def frame_keys(self) -> list[str]:
        """Frame keys that are complete for every committed frame (collected ones and finished derived ones)."""
        return sorted(k for k, tb in self._time_base.items() if tb == FRAME and self.has(k))

    def keys(self, time_base: str | None = None) -> list[str]:
        """Data keys: all, or those of one time base ("step" or "frame")."""
        if time_base not in (None, STEP, FRAME):
            raise StoreError(f"time_base {time_base!r} is not one of 'step', 'frame'")
        return {STEP: self.step_keys, FRAME: self.frame_keys, None: self.step_keys + self.frame_keys}[time_base]

    def _derived(self) -> dict[str, dict]:
        return dict(self._g.attrs.get("derived") or {})

    def has(self, key: str) -> bool:
        """True if `data/<key>` exists and covers all committed rows; a derived array also needs its
        commit in the `derived` attr (so a crashed or outdated encode counts as absent)."""
        tb = self._time_base.get(key)
        if tb is None:
            return False
        arr = self._arrays[f"data/{key}"]
        if tb == STEP:
            return arr.shape[0] >= self.n_steps
        if arr.attrs.get("derived") and (key not in self._derived() or self.stale(key)):
            return False
        return arr.shape[0] >= self.n_frames

    # -- reading ---------------------------------------------------------------------------------------

    def _episode_index(self, i: int) -> int:
        n = self.n_episodes
        j = i + n if i < 0 else i
        if not 0 <= j < n:
            raise IndexError(f"episode {i} out of range for a store of {n} episodes")
        return j

    def step_slice(self, i: int) -> slice:
        i = self._episode_index(i)
        return slice(int(self._ends[i - 1]) if i else 0, int(self._ends[i]))

    def frame_slice(self, i: int) -> slice:
        i = self._episode_index(i)
        return slice(int(self._frame_ends[i - 1]) if i else 0, int(self._frame_ends[i]))

    def array(self, key: str) -> zarr.Array:
        """The zarr array behind `data/<key>`, for chunked reads; rows past `n_steps`/`n_frames` are not data."""
        if key not in self._time_base:
            raise StoreError(f"{self.path} has no array {key!r}; it has {sorted(self._time_base)}")
        return self._arrays[f"data/{key}"]

    def read(self, key: str, start: int | None = None, stop: int | None = None) -> np.ndarray:
        """Committed rows [start, stop) of `data/<key>` as numpy (only what is asked for is read)."""
        end = self.n_steps if self._time_base.get(key) == STEP else self.n_frames
        if self._time_base.get(key) == FRAME and not self.has(key):
            raise StoreError(f"{self.path}: {key} does not cover all frames; run `dimwam encode` again")
        s, e, _ = slice(start, stop).indices(end)
        self.array(key)  # (refuses an unknown key)
        return self._rows(f"data/{key}", s, e)

    def episode(self, i: int) -> dict[str, Any]:
        """All step and (complete) frame arrays of episode `i`, plus `info` (a dict)."""
        ss, fs = self.step_slice(i), self.frame_slice(i)
        out: dict[str, Any] = {k: self._rows(f"data/{k}", ss.start, ss.stop) for k in self.step_keys}
        out.update({k: self._rows(f"data/{k}", fs.start, fs.stop) for k in self.frame_keys})
        j = self._episode_index(i)
        out["info"] = json.loads(self._rows("meta/info", j, j + 1)[0])
        return out

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return (self.episode(i) for i in range(self.n_episodes))

    def infos(self) -> list[dict[str, Any]]:
        return [json.loads(s) for s in self._rows("meta/info", 0, self.n_episodes)] if self.n_episodes else []

    def seeds(self) -> np.ndarray:
        return np.asarray(self._rows("meta/seed", 0, self.n_episodes), dtype=np.int64)

    def successes(self) -> np.ndarray:
        return np.asarray(self._rows("meta/success", 0, self.n_episodes), dtype=bool)

    # -- appending -------------------------------------------------------------------------------------

    def _validate(self, steps: Mapping[str, Any], frames: Mapping[str, Any], info: Mapping[str, Any]):
        steps = {k: np.asarray(v) for k, v in steps.items()}
        frames = {k: np.asarray(v) for k, v in frames.items()}
        for k in list(steps) + list(frames):
            self._check_key(k)
        if both := set(steps) & set(frames):
            raise StoreError(f"keys {sorted(both)} given as both step and frame arrays; pick one time base")
        if not steps:
            raise StoreError("an episode needs at least one step array (e.g. action)")
        lens = {k: v.shape[0] if v.ndim else None for k, v in steps.items()}
        n_steps = next(iter(lens.values()))
        if None in lens.values() or len(set(lens.values())) != 1 or n_steps < 1:
            raise StoreError(f"step arrays must share one length >= 1 along axis 0, got {lens}")
        flens = {k: v.shape[0] if v.ndim else None for k, v in frames.items()}
        if None in flens.values() or len(set(flens.values())) > 1:
            raise StoreError(f"frame arrays must share one length along axis 0, got {flens}")
        n_frames = next(iter(flens.values()), 0)
        if frames:
            if FRAME_STEP not in frames:
                raise StoreError(f"frame arrays need '{FRAME_STEP}' (step index of each frame in its episode)")
            fstep = frames[FRAME_STEP]
            if fstep.ndim != 1 or fstep.dtype.kind not in "iu":
                raise StoreError(f"'{FRAME_STEP}' must be a 1-D integer array, got {fstep.dtype} {fstep.shape}")
            if n_frames and (fstep.min() < 0 or fstep.max() >= n_steps or np.any(np.diff(fstep) <= 0)):
                raise StoreError(f"'{FRAME_STEP}' must increase strictly within [0, {n_steps}); got {fstep.tolist()}")
        for k, v in {**steps, **frames}.items():
            if v.dtype.kind not in "biuf":
                raise StoreError(f"array {k} has dtype {v.dtype}; only bool, int, uint and float are stored")

        expected = self._g.attrs.get("expected_keys")
        derived = self._derived_keys()
        if self.n_episodes == 0 and expected is None:
            want = None  # the first episode fixes the keys
        elif self.n_episodes == 0:
            want = {STEP: set(expected[STEP]), FRAME: set(expected[FRAME])}
        else:
            want = {tb: {k for k, b in self._time_base.items() if b == tb} for tb in (STEP, FRAME)}
        if want is not None:
            frame_given = set(frames) - derived  # derived arrays (latents) may be left out of an append
            frame_want = want[FRAME] - derived
            if set(steps) != want[STEP] or frame_given != frame_want:
                raise StoreError(
                    f"episode keys differ from the store's: steps {sorted(steps)} vs {sorted(want[STEP])}, "
                    f"frames {sorted(frame_given)} vs {sorted(frame_want)}; pass the same keys every episode"
                )
        if self.n_episodes:
            for k, v in {**steps, **frames}.items():
                arr = self._arrays[f"data/{k}"]
                if v.dtype != arr.dtype or v.shape[1:] != arr.shape[1:]:
                    raise StoreError(
                        f"data/{k}: got {v.dtype} {v.shape[1:]} per row, the store has {arr.dtype} "
                        f"{arr.shape[1:]}; cast/reshape before appending"
                    )
            for k in derived & set(frames):
                if self._arrays[f"data/{k}"].shape[0] < self.n_frames:
                    raise StoreError(f"data/{k} does not cover the stored frames; leave it out or re-run `dimwam encode`")

        info = _jsonable(info, "episode info")
        for k, kind in (("seed", int), ("success", bool)):
            if not isinstance(info.get(k), kind) or (kind is int and isinstance(info[k], bool)):
                raise StoreError(f"episode info needs '{k}' as {kind.__name__}, got {info.get(k)!r}")
        for k, n in (("n_steps", n_steps), ("n_frames", n_frames)):
            if info.setdefault(k, n) != n:
                raise StoreError(f"episode info says {k}={info[k]} but the arrays have {n}; fix the caller")
        return steps, frames, info, n_steps, n_frames

    def _derived_keys(self) -> set[str]:
        return {k for k, tb in self._time_base.items()
                if tb == FRAME and self._arrays[f"data/{k}"].attrs.get("derived")}

    def _append_rows(self, name: str, arr: zarr.Array, start: int, values: np.ndarray) -> None:
        """Write `values` at rows [start, start+len) of `arr`, growing it: the shape first, then the chunks.
        (Tests monkeypatch this to simulate a crash at every write.)"""
        arr.resize((start + len(values), *arr.shape[1:]))
        if len(values):
            arr[start : start + len(values)] = values

    def _truncate(self) -> None:
        """Drop rows past the committed lengths: leftovers of a crashed append."""
        committed = {STEP: self.n_steps, FRAME: self.n_frames}
        for name, arr in self._arrays.items():
            if name.startswith("data/"):
                n = committed[self._time_base[name[5:]]]
            else:
                n = self.n_episodes
            if arr.shape[0] > n:
                arr.resize((n, *arr.shape[1:]))

    def _new_array(self, key: str, tb: str, like: np.ndarray, derived: bool = False) -> zarr.Array:
        rows = STEP_CHUNK if tb == STEP else FRAME_CHUNK
        arr = self._g["data"].create_array(
            key, shape=(0, *like.shape[1:]), dtype=like.dtype, chunks=(rows, *like.shape[1:]),
            attributes={"time_base": tb, "derived": derived}, overwrite=True, config={"write_empty_chunks": True},
            **CODECS,
        )
        self._arrays[f"data/{key}"] = arr
        self._time_base[key] = tb
        return arr

    def append_episode(
        self, steps: Mapping[str, Any], frames: Mapping[str, Any], info: Mapping[str, Any]
    ) -> int:
        """Commit one episode; returns its index. `steps`: {key: (T, ...)}, `frames`: {key: (F, ...)} with
        `frame_step`, `info`: JSON-serialisable dict with at least `seed` (int) and `success` (bool)."""
        self._require_writable()
        steps, frames, info, n_steps, n_frames = self._validate(steps, frames, info)
        e, s0, f0 = self.n_episodes, self.n_steps, self.n_frames
        if e == 0:  # nothing committed: arrays left by a crashed first append carry no data
            for key in list(self._time_base):
                del self._g["data"][key]
                del self._arrays[f"data/{key}"], self._time_base[key]
        self._truncate()
        for tb, arrays, start in ((STEP, steps, s0), (FRAME, frames, f0)):
            for key, v in arrays.items():
                arr = self._arrays.get(f"data/{key}")
                if arr is None:  # (not `or`: an empty zarr array is falsy)
                    arr = self._new_array(key, tb, v)
                self._append_rows(f"data/{key}", arr, start, v)
        self._append_rows("meta/seed", self._arrays["meta/seed"], e, np.array([info["seed"]], dtype=np.int64))
        self._append_rows("meta/success", self._arrays["meta/success"], e, np.array([info["success"]]))
        self._append_rows("meta/info", self._arrays["meta/info"], e, np.array([json.dumps(info)], dtype=object))
        self._append_rows("meta/frame_ends", self._arrays["meta/frame_ends"], e,
                          np.array([f0 + n_frames], dtype=np.int64))
        self._append_rows("meta/episode_ends", self._arrays["meta/episode_ends"], e,  # the commit
                          np.array([s0 + n_steps], dtype=np.int64))
        self._ends = np.append(self._ends, s0 + n_steps)
        self._frame_ends = np.append(self._frame_ends, f0 + n_frames)
        return e

    # -- derived frame arrays (encode) ---------------------------------------------------------------

    def write_frame_array(
        self,
        key: str,
        data: np.ndarray | Iterable[np.ndarray],
        attrs_update: Mapping[str, Any] | None = None,
    ) -> None:
        """Write a derived array over all committed frames, e.g. `latent` (F, ...), from one array or an
        iterator of consecutive (f_i, ...) chunks; then commit it with `attrs_update` (e.g. encoder_id)."""
        self._require_writable()
        self._check_key(key)
        if self._time_base.get(key) and not self._arrays[f"data/{key}"].attrs.get("derived"):
            raise StoreError(f"data/{key} holds collected data and cannot be overwritten; pick another key")
        attrs_update = _jsonable(attrs_update or {}, "attrs_update")
        if clash := [k for k in RESERVED_ATTRS if k in attrs_update]:
            raise StoreError(f"attrs {clash} are reserved by the store; rename them")
        # Un-commit first: from here until the end, the array and its attrs count as absent.
        derived = self._derived()
        derived.pop(key, None)
        root = {k: v for k, v in self._g.attrs.items() if k not in attrs_update}
        self._g.attrs.put({**root, "derived": derived})

        n = self.n_frames
        chunks = iter([data]) if isinstance(data, np.ndarray) else iter(data)
        arr, written = None, 0
        for chunk in chunks:
            chunk = np.asarray(chunk)
            if arr is None:
                arr = self._new_array(key, FRAME, chunk, derived=True)
                arr.resize((n, *chunk.shape[1:]))
            if chunk.dtype != arr.dtype or chunk.shape[1:] != arr.shape[1:] or written + len(chunk) > n:
                raise StoreError(f"{key}: chunk {chunk.dtype} {chunk.shape} does not fit {arr.dtype} "
                                 f"{arr.shape} after {written} rows; yield consecutive chunks of one shape")
            arr[written : written + len(chunk)] = chunk
            written += len(chunk)
        if written != n:
            raise StoreError(f"{key}: got {written} rows for {n} committed frames; write one row per frame")
        derived[key] = attrs_update
        self._g.attrs.put({**root, **attrs_update, "derived": derived})  # the commit

    # -- integrity: every chunk the committed rows need exists and decodes ------------------------------

    def _chunk_key(self, name: str, i: int) -> str:
        """The key of the i-th row chunk of array `name` (every array has one chunk across its other axes)."""
        arr = self._arrays[name]
        return arr.metadata.encode_chunk_key((i,) + (0,) * (arr.ndim - 1))

    def _committed_rows(self, name: str) -> int:
        if name.startswith("data/"):
            return self.n_steps if self._time_base[name[5:]] == STEP else self.n_frames
        return self.n_episodes

    def _episodes_of(self, name: str, lo: int, hi: int) -> tuple[int, int]:
        """First and last committed episode with rows in [lo, hi) of array `name`."""
        if not name.startswith("data/"):
            return lo, max(lo, hi - 1)
        ends = self._ends if self._time_base[name[5:]] == STEP else self._frame_ends
        first, last = np.searchsorted(ends, [lo, max(lo, hi - 1)], side="right")
        return int(min(first, len(ends) - 1)), int(min(last, len(ends) - 1))

    def _chunk_damage(self, name: str, i: int, deep: bool, rows: int | None = None) -> Damage | None:
        """Chunk i of `name` if it is missing (a stat) or, with `deep`, does not decode; else None."""
        arr = self._arrays[name]
        c = arr.chunks[0]
        lo, hi = i * c, min((i + 1) * c, arr.shape[0] if rows is None else rows)
        key = self._chunk_key(name, i)
        problem = None
        if not (self.path / name / key).is_file():
            problem = "missing"
        elif deep:
            try:
                arr[lo:hi]
            except Exception as exc:  # noqa: BLE001 - each codec raises its own type for bad bytes
                problem = f"corrupt ({type(exc).__name__}: {exc})".replace("\n", " ")[:160]
        derived = bool(arr.attrs.get("derived")) and name.startswith("data/")
        return None if problem is None else Damage(name, key, problem, self._episodes_of(name, lo, hi), derived)

    def refusal(self, d: Damage) -> str:
        """The one-line message for damage `d`: what is broken, whose episodes, and the command that repairs it."""
        a, b = d.episodes
        eps = f"episode {a}" if a == b else f"episodes {a}-{b}"
        out = self.path.parent
        if d.array.startswith("meta/"):
            fix = "the commit record cannot be re-collected; re-create the dataset with `dimwam collect`"
        elif d.derived:
            fix = f"run `dimwam collect --repair {out}` and then `dimwam encode {out}`"
        else:
            fix = f"run `dimwam collect --repair {out}` to re-collect them"
        return f"{self.path} is damaged: {d.array} chunk {d.chunk} is {d.problem} ({eps}); {fix}"

    def _unfinished_repair(self, episodes: list[int]) -> str:
        return (f"{self.path}: episodes {episodes} are being repaired (an interrupted `dimwam collect --repair`); "
                f"run `dimwam collect --repair {self.path.parent}` to finish")

    def _rows(self, name: str, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) of array `name`, refusing (StoreError, one line) a missing or undecodable chunk
        instead of returning zarr's fill value or its codec's traceback."""
        arr = self._arrays[name]
        if stop <= start:
            return arr[start:stop]
        if name.startswith("data/") and self._repairing:
            a, b = self._episodes_of(name, start, stop)
            if pending := sorted(self._repairing & set(range(a, b + 1))):
                raise StoreError(self._unfinished_repair(pending))
        chunks = range(start // arr.chunks[0], (stop - 1) // arr.chunks[0] + 1)
        for i in chunks:
            if d := self._chunk_damage(name, i, deep=False):
                raise StoreError(self.refusal(d))
        try:
            return arr[start:stop]
        except Exception:  # noqa: BLE001 - find the chunk that does not decode, and name it
            for i in chunks:
                if d := self._chunk_damage(name, i, deep=True):
                    raise StoreError(self.refusal(d)) from None
            raise

    def damage(self, deep: bool = False) -> list[Damage]:
        """Every chunk the committed rows need that is missing (a listing) or, with `deep`, does not decode.
        Derived arrays that are not committed (absent, or stale after a repair) need none."""
        found = []
        for name, arr in sorted(self._arrays.items()):
            if name.startswith("data/") and not self.has(name[5:]):
                continue
            rows = self._committed_rows(name)
            if arr.shape[0] < rows:  # `verify` reports the short array
                continue
            for i in range(-(-rows // arr.chunks[0])):
                if d := self._chunk_damage(name, i, deep, rows):
                    found.append(d)
        return found

    def require_intact(self) -> None:
        """Refuse (StoreError, one line) a store with a missing chunk or an unfinished repair; a stat per chunk."""
        if self._repairing:
            raise StoreError(self._unfinished_repair(sorted(self._repairing)))
        if found := self.damage():
            more = f" (and {len(found) - 1} more damaged chunks: `dimwam info` lists them)" if len(found) > 1 else ""
            raise StoreError(self.refusal(found[0]) + more)

    @property
    def unchecked_arrays(self) -> list[str]:
        """Arrays written without the crc32c checksum codec (by a dimwam before it; `dimwam collect --repair`
        rewrites them with it)."""
        return sorted(n for n, a in self._arrays.items() if not any(isinstance(c, Crc32cCodec) for c in a.compressors))

    def stale(self, key: str) -> list[int]:
        """Episodes whose rows of derived array `key` must be recomputed (set by a repair; `dimwam encode`)."""
        return list((self._derived().get(key) or {}).get("stale") or [])

    # -- repair: damaged episodes re-made in place ------------------------------------------------------

    @property
    def repairing(self) -> list[int]:
        """Episodes an unfinished `dimwam collect --repair` still has to re-collect (the repair journal)."""
        return sorted(self._repairing)

    def to_recollect(self, damaged: Iterable[Damage]) -> set[int]:
        """The episodes a repair must collect again: those journaled, and those with rows in a damaged chunk of
        a collected array (damage to a derived array is recomputed, not re-collected; to the commit record, meta/*,
        it cannot be repaired: the seeds are in it)."""
        collected = (d for d in damaged if d.array.startswith("data/") and not d.derived)
        return self._repairing | {i for d in collected for i in d.covered}

    def begin_repair(self, episodes: Iterable[int], damaged: Iterable[Damage] = ()) -> None:
        """Start re-making `episodes` in place: journal them (root attr `repairing`) and mark every derived
        array stale for them, in one atomic attrs write; then delete the `damaged` chunk files, so that the
        partial writes of `rewrite_episode`/`rewrite_frame_rows` never decode their bad bytes. Derived-array
        damage only marks its episodes stale. A crash anywhere leaves the journal, and the next repair redoes it."""
        self._require_writable()
        damaged = list(damaged)
        journal = self._repairing | {int(i) for i in episodes}
        derived = self._derived()
        for key, entry in derived.items():
            hit = {i for d in damaged if d.array == f"data/{key}" for i in d.covered}
            if stale := set(entry.get("stale") or []) | journal | hit:
                derived[key] = {**entry, "stale": sorted(stale)}
        self._update_attrs(repairing=sorted(journal), derived=derived)
        self._repairing = journal
        for d in damaged:
            (self.path / d.array / d.chunk).unlink(missing_ok=True)

    def _write_rows(self, name: str, start: int, values: np.ndarray) -> None:
        """Overwrite rows [start, start+len) of array `name` (tests monkeypatch this to kill a repair)."""
        self._arrays[name][start : start + len(values)] = values

    def rewrite_episode(self, i: int, steps: Mapping[str, Any], frames: Mapping[str, Any],
                        info: Mapping[str, Any]) -> bool:
        """Overwrite journaled episode `i` with its re-collection (same seed, so the same number of steps and
        frames), then drop it from the journal; returns whether its info is unchanged. Derived arrays stay stale."""
        self._require_writable()
        if i not in self._repairing:
            raise StoreError(f"episode {i} is not being repaired; start with `begin_repair`")
        steps, frames, info, n_steps, n_frames = self._validate(steps, frames, info)
        ss, fs = self.step_slice(i), self.frame_slice(i)
        if (n_steps, n_frames) != (ss.stop - ss.start, fs.stop - fs.start):
            raise StoreError(f"episode {i} (seed {info['seed']}) came back with {n_steps} steps and {n_frames} frames, "
                             f"the store has {ss.stop - ss.start} and {fs.stop - fs.start}: the simulator did not replay "
                             "the seed exactly here; re-collect the dataset into a new --out")
        try:
            old = json.loads(self._arrays["meta/info"][i : i + 1][0])
        except Exception:  # noqa: BLE001 - a damaged info is what is being repaired
            old = None
        for key, v in steps.items():
            self._write_rows(f"data/{key}", ss.start, v)
        for key, v in frames.items():
            self._write_rows(f"data/{key}", fs.start, v)
        self._write_rows("meta/success", i, np.array([info["success"]]))
        self._write_rows("meta/info", i, np.array([json.dumps(info)], dtype=object))
        self._repairing.discard(i)
        self._update_attrs(repairing=sorted(self._repairing))
        return old == info

    def rewrite_frame_rows(self, key: str, episodes: Iterable[int], rows: Any) -> None:
        """Recompute derived frame array `key` for `episodes` in place, `rows(start, stop)` giving the rows of
        frames [start, stop); then clear their stale mark (one attrs write: a crash leaves them stale)."""
        self._require_writable()
        episodes = sorted(set(episodes))
        for i in episodes:
            fs = self.frame_slice(i)
            for a in range(fs.start, fs.stop, FRAME_CHUNK):
                b = min(a + FRAME_CHUNK, fs.stop)
                self._write_rows(f"data/{key}", a, np.asarray(rows(a, b), dtype=self._arrays[f"data/{key}"].dtype))
        derived = self._derived()
        derived[key] = {**derived[key], "stale": sorted(set(self.stale(key)) - set(episodes))}
        self._update_attrs(derived=derived)

    def _update_attrs(self, **kv: Any) -> None:
        """One atomic write of the root attrs with `kv` changed; an empty `repairing` journal and empty `stale`
        marks are left out, so a repaired store's attrs equal the undamaged store's."""
        root = {**self._g.attrs, **kv}
        if not root.get("repairing"):
            root.pop("repairing", None)
        root["derived"] = {k: {a: v for a, v in e.items() if a != "stale" or v} for k, e in root["derived"].items()}
        self._g.attrs.put(root)

    def _rewrite_dir(self) -> Path:
        return self.path.with_name(f".{self.path.name}.rewrite")

    def add_checksums(self) -> list[str]:
        """Rewrite every array written without the crc32c codec (`unchecked_arrays`) with it, values unchanged;
        returns their names. Each is copied beside the store (`.NAME.rewrite/`), then swapped in by two renames;
        `open` refuses a store whose swap a crash interrupted, and a rerun finishes it."""
        self._require_writable()
        self._truncate()  # rows past the commit record are not copied
        root, done = self._rewrite_dir(), []
        for name in self.unchecked_arrays:
            arr, tmp, old = self._arrays[name], root / name, root / (name + ".old")
            if not (tmp / ".complete").exists():
                shutil.rmtree(tmp, ignore_errors=True)
                with zarr.config.set(_ZARR_CONFIG):
                    new = zarr.create_array(tmp, shape=arr.shape, dtype=arr.metadata.data_type, chunks=arr.chunks,
                                            fill_value=arr.fill_value, attributes=dict(arr.attrs), zarr_format=3,
                                            **CODECS)
                for a in range(0, arr.shape[0], arr.chunks[0]):
                    new[a : a + arr.chunks[0]] = self._rows(name, a, min(a + arr.chunks[0], arr.shape[0]))
                (tmp / ".complete").touch()
            if (self.path / name).exists():
                os.rename(self.path / name, old)
            os.rename(tmp, self.path / name)
            (self.path / name / ".complete").unlink()
            shutil.rmtree(old, ignore_errors=True)
            done.append(name)
        shutil.rmtree(root, ignore_errors=True)
        with zarr.config.set(_ZARR_CONFIG):
            self._load()
        return done

    # -- checks and summary ----------------------------------------------------------------------------

    def verify(self, bags_dir: str | os.PathLike | None = None, deep: bool = False) -> list[str]:
        """Problems with the committed episodes (empty if none): the commit record, every chunk the committed
        rows need (present: a listing; with `deep`, also decoded), an unfinished repair; with `bags_dir`, also
        that each episode's bag (`info["bag"]`, relative to bags_dir) is complete (`bag_problem`; decoded with
        `deep`)."""
        problems: list[str] = []
        e, s, f = self.n_episodes, self.n_steps, self.n_frames
        ends, fends = self._ends, self._frame_ends
        if e and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
            problems.append("meta/episode_ends is not strictly increasing from > 0")
        if len(fends) < e:
            problems.append(f"meta/frame_ends has {len(fends)} entries for {e} episodes")
        elif e and (fends[0] < 0 or np.any(np.diff(fends) < 0)):
            problems.append("meta/frame_ends is not non-decreasing from >= 0")
        for n in _META:
            if (have := self._arrays[f"meta/{n}"].shape[0]) < e:
                problems.append(f"meta/{n} has {have} entries for {e} episodes")
        for key, tb in sorted(self._time_base.items()):
            arr = self._arrays[f"data/{key}"]
            need = s if tb == STEP else f
            if arr.shape[0] < need:
                fix = "re-run `dimwam encode`" if arr.attrs.get("derived") else "the dataset is damaged"
                problems.append(f"data/{key} has {arr.shape[0]} rows for {need} committed {tb}s; {fix}")
        if problems:
            return problems
        if self._repairing:
            problems.append(self._unfinished_repair(sorted(self._repairing)))
        damaged = self.damage(deep)
        problems += [self.refusal(d) for d in damaged]
        if self._repairing or any(d.array.startswith("meta/") for d in damaged):
            return problems  # the journaled rows are not data yet; or no episode can be named
        if f and FRAME_STEP in self._time_base and not any(d.array == f"data/{FRAME_STEP}" for d in damaged):
            fstep = self._rows(f"data/{FRAME_STEP}", 0, f)
            for i in range(e):
                fs, ss = self.frame_slice(i), self.step_slice(i)
                x = fstep[fs]
                if len(x) and (x.min() < 0 or x.max() >= ss.stop - ss.start or np.any(np.diff(x) <= 0)):
                    problems.append(f"episode {i}: frame_step outside [0, {ss.stop - ss.start}) or not increasing")
        elif f and FRAME_STEP not in self._time_base:
            problems.append(f"{f} frames but no data/{FRAME_STEP}")
        try:
            infos = self.infos()
        except json.JSONDecodeError as exc:
            return problems + [f"meta/info holds invalid JSON ({exc})"]
        seeds, succ = self.seeds(), self.successes()
        for i, info in enumerate(infos):
            if info.get("seed") != seeds[i] or info.get("success") != succ[i]:
                problems.append(f"episode {i}: info seed/success disagree with meta/seed, meta/success")
        if bags_dir is not None:
            problems += [f"episode {i}: {problem}" for i, problem in self.bag_problems(bags_dir, deep, infos).items()]
        return problems

    def bag_problems(self, bags_dir: str | os.PathLike, deep: bool = False,
                     infos: list[dict] | None = None) -> dict[int, str]:
        """Episode -> what is wrong with its bag under `bags_dir` (`pipeline.bag.bag_problem`), for those with one."""
        from pipeline.bag import bag_problem  # lazy: the store itself needs no ROS tooling

        root, out = Path(bags_dir), {}
        for i, info in enumerate(self.infos() if infos is None else infos):
            if not info.get("bag"):
                out[i] = "info has no 'bag' name"
            elif problem := bag_problem(root / info["bag"], deep):
                out[i] = f"bag {root / info['bag']} {problem}; run `dimwam collect --repair {root.parent}` to re-collect it"
        return out

    def summary(self, bags_dir: str | os.PathLike | None = None, deep: bool = False) -> dict[str, Any]:
        """What the dataset holds, for `dimwam` status output and tests (`deep`: see `verify`)."""
        attrs, infos, succ = self.attrs, self.infos(), self.successes()
        tasks = Counter(str(info.get("task", attrs.get("task", "?"))) for info in infos)
        cameras = attrs.get("cameras") or [k[len("image_"):] for k in self.frame_keys if k.startswith("image_")]
        has_latents = self.has(LATENT)
        answers: dict[str, Counter] = {}  # per task, episodes per value of its memory variable
        for info in infos:
            if "value" in info:
                answers.setdefault(str(info.get("task", "?")), Counter())[json.dumps(info["value"])] += 1
        return {
            "episodes": self.n_episodes,
            "frames": self.n_frames,
            "steps": self.n_steps,
            "tasks": dict(tasks),
            "answers": {t: dict(sorted(c.items())) for t, c in answers.items()},
            "balance": bool(attrs.get("balance", False)),
            "success_rate": float(succ.mean()) if len(succ) else None,
            "seeds": self.seeds().tolist(),
            "cameras": list(cameras),
            "has_latents": has_latents,
            "encoder_id": attrs.get("encoder_id") if has_latents else None,
            "stale_latents": self.stale(LATENT),
            "unchecked_arrays": self.unchecked_arrays,
            "problems": self.verify(bags_dir, deep),
        }

    def __repr__(self) -> str:
        return f"EpisodeStore({str(self.path)!r}, mode={self.mode!r}, episodes={self.n_episodes}, steps={self.n_steps}, frames={self.n_frames})"
