"""Demonstration collection: scripted experts in parallel workers → one bag per episode + one zarr dataset.

Order of writes per episode (crash safety; docs/design.md, "Data"): the worker writes the bag under a temporary
name and renames it when complete; the parent then commits the episode to the store (arrays first, `episode_ends`
last). A seed counts as collected only once committed, so `--resume` redoes any seed whose bag exists but whose
episode is not in the store, and never duplicates one that is.
"""
from __future__ import annotations

import ctypes.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from pipeline.errors import DimwamError
from pipeline.lock import LOCK_NAME, exclusive
from pipeline.store import LATENT, EpisodeStore
from pipeline.workers import run_jobs

EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"
STORE_NAME, BAGS_NAME = "dataset.zarr", "bags"


def check_rendering() -> None:
    """Fail fast, before any worker starts, when the headless GL libraries are missing."""
    backend = os.environ.get("MUJOCO_GL", "egl")
    lib = {"egl": "EGL", "osmesa": "OSMesa"}.get(backend)
    if lib and ctypes.util.find_library(lib) is None:
        pkgs = EGL_PACKAGES if backend == "egl" else "libosmesa6"
        raise DimwamError(f"MUJOCO_GL={backend} but lib{lib} is not installed; run: apt-get install {pkgs}")


@dataclass(frozen=True)
class CollectJob:
    task: str
    seed: int
    env_config: dict
    bag_path: str


def collect_one(job: CollectJob, cache: dict):
    """Worker handler: one expert demonstration, bag written, arrays returned."""
    from pipeline.episode import ExpertDriver, run_episode
    from pipeline.tasks import make_task
    from pipeline.tasks.base import EnvConfig

    crash = os.environ.get("DIMWAM_TEST_CRASH_SEED")  # test hook: die natively once on this seed
    if crash is not None and int(crash) == job.seed:
        marker = Path(job.bag_path).parent / f".crashed_{job.seed}"
        if not marker.exists():
            marker.touch()
            os.abort()
    key = (job.task, repr(sorted(job.env_config.items())))
    if key not in cache:
        cache.clear()  # one env per worker at a time: each holds a GL context and a simulator
        cache[key] = make_task(job.task, EnvConfig.from_dict(job.env_config))
    return run_episode(cache[key], job.seed, ExpertDriver(), bag_path=job.bag_path)


def store_attrs(tasks: list[str], env_config: dict, balance: bool = False) -> dict:
    from pipeline.tasks import task_class
    from pipeline.tasks.base import ACTION_LABELS

    return {"tasks": tasks, "env_config": env_config, "cameras": list(env_config["cameras"]),
            "fps": env_config["control_freq"], "frame_stride": env_config["frame_stride"],
            "image_size": env_config["image_size"], "action_labels": list(ACTION_LABELS),
            "instructions": {t: task_class(t).instruction for t in tasks}, "balance": balance}


def open_output(out: Path, tasks: list[str], env_config: dict, resume: bool, balance: bool = False) -> EpisodeStore:
    """Create `out/` (dataset + bags), or reopen it with --resume after checking it is the same collection."""
    store_path = out / STORE_NAME
    try:
        if resume and store_path.exists():
            store = EpisodeStore.open(store_path, mode="a")
            store.require_intact()  # appending would read a damaged last chunk; repair first
            a = store.attrs
            if a.get("tasks") != tasks or a.get("env_config") != env_config:
                raise DimwamError(f"--resume: {store_path} holds tasks {a.get('tasks')} with env config "
                                  f"{a.get('env_config')}, not {tasks} with {env_config}; use another --out")
            if bool(a.get("balance", False)) != balance:
                was = "with" if a.get("balance") else "without"
                raise DimwamError(f"--resume: {store_path} was collected {was} --balance (its seeds differ); "
                                  f"resume it {was} --balance or use another --out")
            return store
        (out / BAGS_NAME).mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_bytes(b"0" * 1024)
        probe.unlink()
        return EpisodeStore.create(store_path, store_attrs(tasks, env_config, balance))
    except PermissionError as err:
        raise DimwamError(f"cannot write to {out} ({err.strerror}); choose a writable --out") from None
    except OSError as err:
        raise DimwamError(f"cannot write to {out} ({err.strerror}); free space or choose another --out") from None


def plan_jobs(store: EpisodeStore, out: Path, seeds: dict[str, list[int]], env_config: dict) -> list[CollectJob]:
    """Every (task, seed) not yet committed; stale bags of uncommitted seeds are removed so they are redone."""
    from pipeline.bag import bag_name, remove_stale_bag  # lazy: `dimwam info` reads this module's names

    done = {(i["task"], int(i["seed"])) for i in store.infos()}
    jobs = []
    for task, task_seeds in seeds.items():
        for seed in task_seeds:
            if (task, seed) in done:
                continue
            bag = out / BAGS_NAME / bag_name(task, seed)
            remove_stale_bag(bag)
            jobs.append(CollectJob(task, seed, env_config, str(bag)))
    return jobs


def collect(out: Path, seeds: dict[str, list[int]], env_config: dict, workers: int = 1,
            resume: bool = False, on_episode: Callable[[dict], None] | None = None,
            on_plan: Callable[[int], None] | None = None, balance: bool = False) -> EpisodeStore:
    """Collect every task's seeds (`seeds`: task -> seeds, in order) into `out/`; returns the store. `balance`
    only records (and on --resume checks) that the seeds were chosen by `balanced_seeds`. `on_plan(n)` runs once
    with the number of episodes still to collect (fewer on --resume), `on_episode(info)` after each commit."""
    tasks = list(seeds)
    check_rendering()
    out = Path(out)
    if not resume and out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir()):
        raise DimwamError(f"{out} exists and is not empty; pass --resume to continue it or choose another --out")
    with exclusive(out):
        store = open_output(Path(out), tasks, env_config, resume, balance)
        jobs = plan_jobs(store, Path(out), seeds, env_config)
        if on_plan is not None:
            on_plan(len(jobs))
        for _, rec in _results(jobs, workers):
            info = dict(rec.info, bag=Path(rec.bag).name)
            store.append_episode(rec.steps, rec.frames, info)
            if on_episode is not None:
                on_episode(info)
    return store


def repair(out: Path, workers: int = 1, on_plan: Callable[[int], None] | None = None,
           on_episode: Callable[[dict], None] | None = None) -> dict:
    """Re-collect, in place, every episode of `out/` with a damaged chunk or bag (docs/design.md, "Data").

    Demonstrations are deterministic by seed: the damage is found by decoding every chunk and bag
    (`EpisodeStore.damage(deep=True)`, `bag_problems(deep=True)`), the episodes are journaled
    (`begin_repair`), and each is re-collected from its seed and written over its own rows
    (`rewrite_episode`), the journal shrinking after each one, so a kill at any point loses nothing and the
    next `--repair` finishes it. Damaged latents are only marked stale, with those of every re-collected
    episode: `dimwam encode` then redoes just them. Last, arrays written before the checksum codec are
    rewritten with it (`add_checksums`). Returns {"episodes", "identical", "stale_latents", "checksums_added"}."""
    from pipeline.bag import bag_name, remove_stale_bag

    check_rendering()
    out = Path(out)
    if not (out / STORE_NAME).exists():
        raise DimwamError(f"--repair: {out} holds no {STORE_NAME}; give a directory written by `dimwam collect`")
    with exclusive(out):
        store = EpisodeStore.open(out / STORE_NAME, mode="a")
        damaged = store.damage(deep=True)
        if meta := [d for d in damaged if d.array.startswith("meta/")]:
            raise DimwamError(store.refusal(meta[0]))
        episodes = store.to_recollect(damaged) | set(store.bag_problems(out / BAGS_NAME, deep=True))
        store.begin_repair(episodes, damaged)
        infos, env_config = store.infos(), store.attrs["env_config"]
        index, jobs = {}, []
        for i in sorted(episodes):
            task, seed = infos[i]["task"], int(infos[i]["seed"])
            bag = out / BAGS_NAME / bag_name(task, seed)
            remove_stale_bag(bag)
            index[(task, seed)] = i
            jobs.append(CollectJob(task, seed, env_config, str(bag)))
        if on_plan is not None:
            on_plan(len(jobs))
        identical = 0
        for _, rec in _results(jobs, workers):
            info = dict(rec.info, bag=Path(rec.bag).name)
            identical += store.rewrite_episode(index[(info["task"], int(info["seed"]))], rec.steps, rec.frames, info)
            if on_episode is not None:
                on_episode(info)
        rewritten = store.add_checksums()  # a store from before the checksum codec gets it, values unchanged
        return {"episodes": sorted(episodes), "identical": identical, "stale_latents": store.stale(LATENT),
                "checksums_added": rewritten}


def _results(jobs: list[CollectJob], workers: int) -> Iterator:
    return run_jobs("pipeline.collect:collect_one", [((j.task, j.seed), j) for j in jobs], workers=workers)
