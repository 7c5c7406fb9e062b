"""Can the closed-loop policy keep up with the robot? (issue 6)

Each decision the policy encodes the newest frames, writes them to the KV cache and memory, and denoises the
imagined next frame and the next J actions (pipeline/policy.py); those J actions then take J / 20 s on the
robot at 20 Hz. The real-time factor is that chunk duration over the policy's compute time per decision
(`PolicyDriver.compute_s`, averaged per rollout by `replay_one`): >= 1 means the next chunk is ready before the
current one has run out (target on 2 CPU cores with the default preset). Rollouts run exactly as `dimwam
replay` runs them (`pipeline.evaluate.replay_one`, one torch thread per rollout process, so `--workers 2`
fills 2 cores), without bags.

`--skip-video` skips denoising the imagined frame at test time (Fast-WAM): the speed-up is printed next to the
success it costs, from rollouts on the same seeds, interleaved (full, skip, full, ...) so drift on a shared
machine hits both alike. With few rollouts the success counts are only indicative (see the Wilson intervals
in results.md of a real evaluation).

    python bench/replay.py [CKPT] [--episodes 3] [--max-steps N]

Without CKPT the newest data/ckpt/*/ is used; if there is none, an UNTRAINED default-preset model (random
weights, untrained encoder) is built in a temp dir: its timings are real, its success numbers mean nothing.
"""

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.evaluate import ReplayJob, replay_one  # noqa: E402
from pipeline.seeds import EVAL_SEED_BASE  # noqa: E402

CONTROL_HZ = 20
PANDA_LOW = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973, -1.0]  # joint limits + gripper
PANDA_HIGH = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973, 1.0]


def count_cpu_per_decision():
    """Wrap `PolicyDriver.act` to also record the thread CPU time of each decision: on a shared machine the
    wall-clock `compute_s` includes waiting for a core, CPU time is what the policy itself costs."""
    from pipeline.policy import PolicyDriver

    cpu: list[float] = []
    act = PolicyDriver.act

    def timed(self, t, proprio, frames, bag):
        if t % self.J:
            return act(self, t, proprio, frames, bag)
        c0 = time.thread_time()
        out = act(self, t, proprio, frames, bag)
        cpu.append(time.thread_time() - c0)
        return out

    PolicyDriver.act = timed
    return cpu


def find_checkpoint() -> Path | None:
    found = sorted((ROOT / "data" / "ckpt").glob("*/weights.safetensors"), key=lambda p: p.stat().st_mtime)
    return found[-1].parent if found else None


def untrained_checkpoint(out: Path, task: str) -> Path:
    """A default-preset checkpoint with random weights and an untrained encoder, for timing only."""
    import torch

    from dimwam.config import get_preset
    from dimwam.encoder import ImageAutoencoder
    from dimwam.wam import WorldActionModel
    from pipeline.artifacts import save_encoder
    from pipeline.tasks import task_class
    from pipeline.tasks.base import EnvConfig
    from pipeline.training import RunInfo, save_checkpoint

    cls = task_class(task)
    preset = get_preset("default").for_task(cls.tmc)
    torch.manual_seed(0)
    enc = ImageAutoencoder(preset.encoder)
    save_encoder(enc, out / "encoder")
    model = WorldActionModel(preset.model)
    low, high = action_bounds()
    model.set_action_stats(low, high)
    env = EnvConfig(cameras=tuple(preset.data.cameras), image_size=preset.data.image_size,
                    frame_stride=preset.data.frame_stride)
    run = RunInfo(datasets=[], encoder_id=enc.encoder_id, encoder_path=str(out / "encoder"), tasks=[task],
                  instructions={task: cls.instruction}, env_config=env.to_dict(),
                  frame_subsample={cls.tmc: preset.data.stride(cls.tmc)})
    save_checkpoint(out / "untrained-default", model, torch.optim.AdamW(model.parameters()), 0, preset, run, [])
    return out / "untrained-default"


def action_bounds():
    """The demonstrations' action range if data/pbb is there (so random actions stay in the demos' workspace),
    else the Panda's joint limits."""
    store = ROOT / "data" / "pbb" / "dataset.zarr"
    if store.exists():
        from pipeline.store import EpisodeStore

        a = EpisodeStore.open(store).read("action")
        low, high = a.min(0), a.max(0)
        low[-1], high[-1] = -1.0, 1.0
        print(f"action bounds: from {store}")
        return low, high
    print("action bounds: Panda joint limits")
    return np.array(PANDA_LOW, np.float32), np.array(PANDA_HIGH, np.float32)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ckpt", nargs="?", type=Path, help="checkpoint dir (default: newest data/ckpt/*, else untrained)")
    ap.add_argument("--task", help="task (default: the checkpoint's first training task)")
    ap.add_argument("--episodes", type=int, default=3, help="rollouts per mode, on the same seeds")
    ap.add_argument("--max-steps", type=int, default=None, help="cap each rollout (default: the task's horizon)")
    args = ap.parse_args()

    ckpt, label = args.ckpt, "given"
    if ckpt is None:
        ckpt, label = find_checkpoint(), "newest in data/ckpt"
    tmp = None
    if ckpt is None:
        tmp = tempfile.TemporaryDirectory()
        ckpt = untrained_checkpoint(Path(tmp.name), args.task or "put_back_block")
        label = "UNTRAINED default preset, random weights: timings are real, success means nothing"
    cfg = json.loads((ckpt / "config.json").read_text())
    task = args.task or cfg["run"]["tasks"][0]
    J = cfg["preset"]["model"]["backbone"]["actions_per_segment"]
    chunk_s = J / CONTROL_HZ
    print(f"checkpoint: {ckpt} ({label})")
    print(f"preset {cfg['preset']['name']}, step {cfg['step']}, task {task}, J = {J} actions per decision "
          f"= {1000 * chunk_s:.0f} ms of robot time at {CONTROL_HZ} Hz; 1 torch thread (as each replay worker)")

    cache: dict = {}
    cpu = count_cpu_per_decision()

    def rollout(seed, skip, max_steps):
        job = ReplayJob(str(ckpt.resolve()), ckpt.name, task, seed, None, None, None, skip, max_steps)
        t0, n0 = time.perf_counter(), len(cpu)
        info = replay_one(job, cache)
        info["cpu_s_per_decision"] = statistics.fmean(cpu[n0:])
        return info, time.perf_counter() - t0

    rollout(EVAL_SEED_BASE + 999, False, 2 * J)  # warm-up: model load, env build, first-call allocations
    rollout(EVAL_SEED_BASE + 999, True, 2 * J)
    results = {False: [], True: []}
    seeds = [EVAL_SEED_BASE + i for i in range(args.episodes)]
    for seed in seeds:
        for skip in (False, True):
            info, wall = rollout(seed, skip, args.max_steps)
            results[skip].append(info)
            print(f"  seed {seed} {'skip-video' if skip else 'full      '}: {info['decisions']:4d} decisions, "
                  f"{1000 * info['compute_s_per_decision']:6.1f} ms/decision wall, "
                  f"{1000 * info['cpu_s_per_decision']:6.1f} ms CPU, rollout {wall:6.1f} s, "
                  f"{'success' if info['success'] else 'failure'} (stages {info['stages_done']}/{info['n_stages']})")

    def med(skip, key):
        return statistics.median(r[key] for r in results[skip])

    n = len(seeds)
    ok_full, ok_fast = (sum(r["success"] for r in results[s]) for s in (False, True))
    print(f"policy compute per decision (median over rollouts): full {1000 * med(False, 'compute_s_per_decision'):.1f} "
          f"ms wall / {1000 * med(False, 'cpu_s_per_decision'):.1f} ms CPU, skip-video "
          f"{1000 * med(True, 'compute_s_per_decision'):.1f} ms wall / {1000 * med(True, 'cpu_s_per_decision'):.1f} ms "
          f"CPU; chunk duration {1000 * chunk_s:.0f} ms; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for skip, name in ((False, "full video  "), (True, "--skip-video")):
        print(f"real-time factor {name} (chunk / compute, target >= 1): "
              f"{chunk_s / med(skip, 'compute_s_per_decision'):.2f} wall, {chunk_s / med(skip, 'cpu_s_per_decision'):.2f} CPU")
    print(f"--skip-video speed-up: {med(False, 'compute_s_per_decision') / med(True, 'compute_s_per_decision'):.2f}x "
          f"wall, {med(False, 'cpu_s_per_decision') / med(True, 'cpu_s_per_decision'):.2f}x CPU; "
          f"success full {ok_full}/{n} vs skip-video {ok_fast}/{n}" + (" (untrained: meaningless)" if tmp is not None else ""))
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
