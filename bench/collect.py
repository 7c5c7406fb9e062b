"""Benchmark of demonstration collection (`dimwam collect`, issue 2).

Rendering dominates the cost of a demonstration (~6 ms per physics step, ~110 ms with two 128 px cameras at
robosuite's default quality; docs/design.md, "Tasks"). Collection therefore renders only the frames the model uses
(one every `frame_stride` = 4 control steps; joints and actions are still logged every step), switches off
reflections and multisampling, and runs one simulator per core. Measured in one run, on the same task, cameras
and image size:

1. plain    a plain robosuite loop: the task env with `use_camera_obs=True` (every camera rendered at every
            step, robosuite's default render settings: `EnvConfig(fast_render=False)`), one process, stepping
            the expert's recorded actions, writing nothing;
2. loop     our episode loop in one process (`run_episode`, render every 4th step, fast render), no writing;
3. logged   the same loop writing the bag and appending to the zarr store (alternating with 2, same env,
            both in a child process with the workers' thread settings);
4. collect  `pipeline.collect.collect` end to end with `--workers` processes: worker start-up, expert, renders,
            bags and zarr all included (also printed: the rate once every worker has started).

Printed: control steps per second of each, the logging overhead logged/loop (target <= 1.15x) and, last, the
throughput ratio collect/plain (target >= 4x on 2 cores). The machine is shared: the load average is printed
before and after, and only ratios measured in the same run should be compared.

    python bench/collect.py [--task put_back_block] [--episodes 6] [--workers 2]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from pipeline.collect import collect, store_attrs  # noqa: E402
from pipeline.episode import ExpertDriver, run_episode  # noqa: E402
from pipeline.seeds import train_seeds  # noqa: E402
from pipeline.store import EpisodeStore  # noqa: E402
from pipeline.tasks import make_task, resolve_tasks, task_class  # noqa: E402
from pipeline.tasks.base import EnvConfig  # noqa: E402


def plain_robosuite_env(task: str, cfg: EnvConfig):
    """The task env as a plain robosuite user would run it: camera observables on, sampled at every control
    step, default render quality. (`MemoryTaskEnv` passes `use_camera_obs=False` to robosuite; this flips it
    back at the point where robosuite builds its observables.)"""
    cls = task_class(task)

    class PlainCameraObs(cls):
        def _setup_observables(self):
            self.use_camera_obs = True
            return super()._setup_observables()

    return PlainCameraObs(config=dataclasses.replace(cfg, fast_render=False))


def bench_plain(task: str, cfg: EnvConfig, seed: int, n_steps: int) -> float:
    """Control steps/s of robosuite's own step() with camera observations, replaying the expert's actions."""
    expert_env = make_task(task, cfg)
    actions = run_episode(expert_env, seed, ExpertDriver(), render=False).steps["action"].astype(np.float64)
    expert_env.close()
    env = plain_robosuite_env(task, cfg)
    env.reset_episode(seed)
    n = min(n_steps, len(actions))
    start = time.perf_counter()
    for a in actions[:n]:
        obs, _, _, _ = env.step(a)
    dt = time.perf_counter() - start
    for cam in cfg.cameras:  # the baseline really rendered every camera
        assert obs[f"{cam}_image"].shape == (cfg.image_size, cfg.image_size, 3), obs.keys()
    env.close()
    return n / dt


def bench_logging(task: str, cfg: EnvConfig, seeds: list[int], work: Path) -> dict[str, list[float]]:
    """Seconds (wall and CPU) per control step of `loop` and `logged`, one env, the arms alternating per seed.
    Runs in a child process with the collection workers' settings (pipeline/workers.py: one BLAS and one
    llvmpipe thread), so it times the loop as `collect` runs it, and its CPU time is nearly immune to the
    other processes on a shared machine."""
    env = make_task(task, cfg)
    store = EpisodeStore.create(work / "overhead.zarr", store_attrs([task], cfg.to_dict()))
    out = {f"{arm}_{clock}": [] for arm in ("loop", "logged") for clock in ("wall", "cpu")}
    # warm-up of both arms (GL context, message definitions, the store's arrays): one-off costs of a collection
    rec = run_episode(env, seeds[0], ExpertDriver(), bag_path=work / "overhead_bags" / "warmup", render=True,
                      max_steps=20)
    store.append_episode(rec.steps, rec.frames, dict(rec.info, bag="warmup"))
    for seed in seeds:
        for arm in ("loop", "logged"):
            w0, c0 = time.perf_counter(), time.process_time()
            bag = work / "overhead_bags" / f"ep{seed}" if arm == "logged" else None
            rec = run_episode(env, seed, ExpertDriver(), bag_path=bag, render=True)
            if arm == "logged":
                store.append_episode(rec.steps, rec.frames, dict(rec.info, bag=Path(rec.bag).name))
            n = rec.info["n_steps"]
            out[f"{arm}_wall"].append((time.perf_counter() - w0) / n)
            out[f"{arm}_cpu"].append((time.process_time() - c0) / n)
    env.close()
    return out


def bench_logging_in_child(task: str, episodes: int) -> dict[str, list[float]]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, __file__, "--task", task, "--overhead-episodes", str(episodes),
                           "--overhead-child"], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"overhead child failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _pair_ratio(num: list[float], den: list[float]) -> float:
    """Median over seeds of num/den, each pair timed back to back (drift on a shared machine cancels)."""
    return statistics.median(a / b for a, b in zip(num, den))


def bench_collect(task: str, cfg: EnvConfig, seeds: list[int], workers: int, work: Path) -> dict:
    """A whole `collect` run, worker start-up included: steps, seconds, and the steady-state rate after every
    worker has committed its first episode (what a long collection approaches; None if too few episodes)."""
    commits = []  # (time, n_steps) per committed episode
    start = time.perf_counter()
    store = collect(work / "collect", {task: seeds}, cfg.to_dict(), workers=workers,
                    on_episode=lambda info: commits.append((time.perf_counter(), info["n_steps"])))
    dt = time.perf_counter() - start
    assert store.n_episodes == len(seeds) and store.verify(work / "collect" / "bags") == []
    k = max(workers, 1)  # the first k commits each carry one worker's start-up
    steady = None
    if len(commits) > k:
        steady = sum(n for _, n in commits[k:]) / (commits[-1][0] - commits[k - 1][0])
    return {"rate": store.n_steps / dt, "steps": store.n_steps, "seconds": dt, "steady": steady}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="put_back_block")
    ap.add_argument("--episodes", type=int, default=6, help="episodes of the `collect` run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--overhead-episodes", type=int, default=3, help="episodes per arm of the logging overhead")
    ap.add_argument("--plain-steps", type=int, default=80, help="control steps of the plain robosuite loop")
    ap.add_argument("--overhead-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    [task] = resolve_tasks([args.task])
    cfg = EnvConfig()
    work = Path(tempfile.mkdtemp(prefix="bench_collect_"))
    try:
        if args.overhead_child:
            print(json.dumps(bench_logging(task, cfg, train_seeds(args.overhead_episodes, 100), work)))
            return
        print(f"task {task}, cameras {','.join(cfg.cameras)} at {cfg.image_size} px, frame_stride "
              f"{cfg.frame_stride}, {os.cpu_count()} cpus, MUJOCO_GL={os.environ['MUJOCO_GL']}, "
              f"load average {os.getloadavg()[0]:.1f}", flush=True)
        plain = bench_plain(task, cfg, 0, args.plain_steps)
        print(f"plain    robosuite, camera obs at every step, default render, 1 process  {plain:7.1f} steps/s",
              flush=True)
        o = bench_logging_in_child(task, args.overhead_episodes)
        loop, logged = 1 / statistics.median(o["loop_wall"]), 1 / statistics.median(o["logged_wall"])
        print(f"loop     run_episode, render every {cfg.frame_stride}th step, fast render, 1 process    "
              f"{loop:7.1f} steps/s  ({1e3 * statistics.median(o['loop_cpu']):.1f} ms CPU/step)")
        print(f"logged   the same + bag + zarr append, 1 process                        {logged:7.1f} steps/s  "
              f"({1e3 * statistics.median(o['logged_cpu']):.1f} ms CPU/step)", flush=True)
        c = bench_collect(task, cfg, train_seeds(args.episodes), args.workers, work)
        rate = c["rate"]
        print(f"collect  {args.episodes} episodes, {args.workers} workers, end to end, {c['steps']} steps in "
              f"{c['seconds']:.1f} s {rate:7.1f} steps/s")
        if c["steady"]:
            print(f"         after each worker's first episode (start-up excluded)              "
                  f"{c['steady']:7.1f} steps/s")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    print(f"render savings alone (loop / plain, 1 process): {loop / plain:.2f}x")
    print(f"logging overhead (logged / loop time per step): wall {_pair_ratio(o['logged_wall'], o['loop_wall']):.3f}x, "
          f"CPU {_pair_ratio(o['logged_cpu'], o['loop_cpu']):.3f}x  (target <= 1.15x)")
    print(f"throughput ratio (collect / plain): {rate / plain:.2f}x  (target >= 4x on 2 cores)")


if __name__ == "__main__":
    main()
