"""The training loop of `dimwam train` (issue 5): one loop for DiM-WAM, its no-memory baseline and every ablation.

Each optimiser step draws `batch_size × grad_accum` episode windows. A window is a random run of S segments of
one episode; its row carries the episode from frame 0 up to the window's end, so `WorldActionModel.loss` writes
memory from the episode's first segment and backpropagates through the last four writes of each segment
(four-segment truncated BPTT; docs/design.md, "Model"). AdamW with linear warm-up, gradient clipping, gradient
accumulation.

Checkpoints (`CKPT/`): `weights.safetensors` (model, incl. the action bounds as buffers), `config.json` (the
resolved preset, datasets, encoder id, tasks and instructions, env config), `state.pt` (optimizer, step) and
`metrics.jsonl`, written to a temporary dir and renamed. Randomness is derived from (seed, step, rank) at every
step, so `--resume` continues exactly: 2×N steps with a resume in between give the weights of 2N straight on CPU.

Under `torchrun`, the model is wrapped in DistributedDataParallel (gloo on CPU, nccl on CUDA); each rank draws
its own windows and rank 0 writes checkpoints.
"""
from __future__ import annotations

import json
import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from safetensors.torch import save_file

from dimwam.config import config_from_dict, config_to_dict
from pipeline.artifacts import atomic_dir, damaged_checkpoint, load_weights, read_json
from pipeline.dataset import Episode, action_bounds
from pipeline.errors import DimwamError
from pipeline.lock import LOCK_NAME, exclusive

CKPT_SCHEMA = 1


def config_difference(then, now, path: str = "", limit: int = 2) -> str:
    """The first `limit` differing entries of two nested config dicts, as "path: old -> new" (for messages)."""
    diffs = []

    def walk(a, b, p):
        if isinstance(a, dict) and isinstance(b, dict):
            for k in list(a) + [k for k in b if k not in a]:
                walk(a.get(k), b.get(k), f"{p}.{k}" if p else k)
        elif a != b:
            diffs.append(f"{p}: {json.dumps(a)[:60]} -> {json.dumps(b)[:60]}")

    walk(then, now, path)
    return "; ".join(diffs[:limit]) + (f"; and {len(diffs) - limit} more" if len(diffs) > limit else "")


def window_span(frames: int, segments: int, gen: torch.Generator) -> tuple[int, int]:
    """(start, stop) of one training window of `segments` segments in an episode of `frames` frames.

    The paper trains on whole episodes, every segment alike. A window of S segments drawn with its start uniform
    in [0, F - S] would see the first and last segments of an episode S times less often than the middle ones
    (segment 1, the first action chunk, in 2 of every F - S + 1 windows), and those are where the task starts
    and where the memory decision is made. So the start is drawn uniform in [-(S - 1), F - 1], the window that
    contains segment `start` of the episode's extension, and clamped into the episode: every segment is covered
    with probability at least S / (F + S - 1), the middle ones exactly so, and the ones within S of an end (where
    the clamped windows pile up) at most (2S - 1) / (F + S - 1) (tests/test_train.py).
    """
    u = int(torch.randint(-(segments - 1), max(1, frames), (1,), generator=gen))
    start = min(max(0, u), max(0, frames - segments))
    return start, min(frames, start + segments)


def batch_windows(episodes: list[Episode], segments: int, n: int, gen: torch.Generator, horizon: int = 1) -> dict:
    """`n` random training windows as a `WorldActionModel.loss` batch (rows padded to the longest prefix).

    With an action horizon of `horizon` segments (model.backbone.action_horizon), a row also carries the
    (horizon - 1) J actions after its window's actions, the targets of its last segments' chunks; past the
    episode's end they are padding (action mask False)."""
    from dimwam import wam as W

    picks = torch.randint(0, len(episodes), (n,), generator=gen).tolist()
    rows = []
    for p in picks:
        e = episodes[p]
        F = e.latents.shape[0]
        rows.append((e, *window_span(F, segments, gen)))
    Fm = max(stop for _, _, stop in rows)
    J = episodes[0].actions.shape[0] // episodes[0].latents.shape[0]
    lat = torch.zeros(n, Fm, *episodes[0].latents.shape[1:])
    act = torch.zeros(n, (Fm + horizon - 1) * J, episodes[0].actions.shape[1])
    mask = torch.zeros(n, (Fm + horizon - 1) * J, dtype=torch.bool)
    for r, (e, start, stop) in enumerate(rows):
        lat[r, :stop] = e.latents[:stop]
        t = min((stop + horizon - 1) * J, e.actions.shape[0])
        act[r, :t] = e.actions[:t]
        mask[r, :t] = e.action_mask[:t]
    return {W.LATENTS: lat, W.ACTIONS: act, W.ACTION_MASK: mask,
            W.NUM_FRAMES: torch.tensor([stop for _, _, stop in rows]),
            W.EPISODE_FRAMES: torch.tensor([e.latents.shape[0] for e, _, _ in rows]),
            W.START: torch.tensor([start for _, start, _ in rows]),
            W.INSTRUCTION: [e.instruction for e, _, _ in rows]}


class _LossModule(torch.nn.Module):
    """DDP wraps `forward`; the model's objective is `loss`, so forward calls it."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch, generator):
        return self.model.loss(batch, generator=generator)


@dataclass
class RunInfo:
    """What a checkpoint records beside the preset, and what `--resume` and replay check against."""

    datasets: list[str]
    encoder_id: str | None
    encoder_path: str | None
    tasks: list[str]
    instructions: dict
    env_config: dict
    frame_subsample: dict  # tmc -> input-frame stride used in training


def lr_at(step: int, lr: float, warmup: int, schedule: str = "constant", total: int = 1) -> float:
    """The rate of optimiser step `step` (0-based) of a `total`-step run: linear warm-up, then constant, or a
    cosine from `lr` down to 0 at the last step."""
    if warmup > 0 and step < warmup:
        return lr * (step + 1) / warmup
    if schedule == "cosine":
        span = max(1, total - 1 - warmup)
        return lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / span)))
    return lr


def save_checkpoint(path: Path, model, opt, step: int, preset, run: RunInfo, metrics: list[dict]) -> None:
    with atomic_dir(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}, str(tmp / "weights.safetensors"))
        cfg = {"schema_version": CKPT_SCHEMA, "preset": config_to_dict(preset), "run": run.__dict__, "step": step}
        (tmp / "config.json").write_text(json.dumps(cfg, indent=1))
        torch.save({"optimizer": opt.state_dict(), "step": step}, tmp / "state.pt")
        with open(tmp / "metrics.jsonl", "w") as f:
            for m in metrics:
                f.write(json.dumps(m) + "\n")


def read_checkpoint_config(path: Path) -> dict:
    cfg_file = Path(path) / "config.json"
    if not (Path(path) / "weights.safetensors").exists() or not cfg_file.exists():
        raise DimwamError(f"{path} is not a checkpoint (needs weights.safetensors and config.json); "
                          "train one with `dimwam train DIR --out CKPT`")
    cfg = read_json(cfg_file)
    if not isinstance(cfg, dict):
        raise damaged_checkpoint(cfg_file, "does not hold a JSON object")
    if cfg.get("schema_version", 0) > CKPT_SCHEMA:
        raise DimwamError(f"{path} was written by a newer dimwam (checkpoint schema {cfg['schema_version']} > "
                          f"{CKPT_SCHEMA}); upgrade dimwam")
    return cfg


def checkpoint_run(path: Path, preset_cls) -> tuple:
    """(preset, RunInfo, step) recorded in checkpoint `path`'s config.json; a config that does not parse into
    them is refused as damaged (one line)."""
    cfg = read_checkpoint_config(path)
    try:
        return config_from_dict(preset_cls, cfg["preset"]), RunInfo(**cfg["run"]), int(cfg["step"])
    except (DimwamError, TypeError, KeyError, ValueError) as exc:
        raise damaged_checkpoint(Path(path) / "config.json",
                                 f"does not describe a model ({type(exc).__name__}: {exc})") from None


def build_model(cfg):
    """The policy a ModelConfig describes: the BC reference (dimwam/bc.py) when `cfg.bc` is set, else the world
    action model. Both take the same training batches (`loss`) and run closed loop by `stream` (pipeline/policy.py)."""
    if cfg.bc is not None:
        from dimwam.bc import BCPolicy

        return BCPolicy(cfg)
    from dimwam.wam import WorldActionModel

    return WorldActionModel(cfg)


def load_model(path: Path, device: str = "cpu"):
    """(model, preset, run info, step) from a checkpoint directory."""
    from dimwam.config import Preset

    preset, run, step = checkpoint_run(path, Preset)
    model = build_model(preset.model)
    load_weights(model, path)
    return model.to(device).eval(), preset, run, step


def _dist():
    """(rank, world, device) and process-group set-up under torchrun."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", 1))
    rank = int(os.environ.get("RANK", 0))
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    if world > 1 and not dist.is_initialized():
        if dev == "cuda":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        dist.init_process_group("nccl" if dev == "cuda" else "gloo")
    return rank, world, dev


def train(out: Path, preset, episodes: list[Episode], run: RunInfo, steps: int | None = None, resume: bool = False,
          checkpoint_every: int = 200, on_step: Callable[[dict], None] | None = None,
          on_plan: Callable[[int], None] | None = None) -> dict:
    """Train (or resume) into `out`; returns the last metrics row. `on_plan(n)` runs once with the number of
    steps still to make (fewer on --resume), `on_step(row)` after each. Rank 0, the one writer of `out`, holds
    `checkpoint_lock(out)` for the whole run, so that a second `dimwam train --resume` into the same OUT is
    refused rather than interleaving its checkpoints with the first's."""
    dist = _dist()
    with checkpoint_lock(out) if dist[0] == 0 else nullcontext():
        return _train(out, preset, episodes, run, steps, resume, checkpoint_every, on_step, on_plan, dist)


def checkpoint_lock(out: Path):
    """The one-writer lock of checkpoint dir `out` (pipeline/lock.py): the file .NAME.dimwam.lock beside it, since
    every save replaces the dir itself (a lock file inside would go with the old dir)."""
    out = Path(out)
    return exclusive(out, lock=out.with_name(f".{out.name}{LOCK_NAME}"))


def _train(out, preset, episodes, run, steps, resume, checkpoint_every, on_step, on_plan, dist) -> dict:
    rank, world, dev = dist
    tc = preset.train
    total_steps = steps if steps is not None else tc.steps
    torch.manual_seed(tc.seed)  # the same initial weights on every rank and in every rerun
    model = build_model(preset.model)
    model.set_action_stats(*action_bounds(episodes))
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    start, metrics = 0, []
    if resume and (out / "weights.safetensors").exists():
        then_preset, then_run, _ = checkpoint_run(out, type(preset))
        def as_json(p):
            return json.loads(json.dumps(config_to_dict(p)))

        # the recorded preset goes through the dataclasses: a field added since (at its default) is no difference
        then = {"preset": as_json(then_preset), "encoder_id": then_run.encoder_id, "datasets": sorted(then_run.datasets)}
        now = {"preset": as_json(preset), "encoder_id": run.encoder_id, "datasets": sorted(run.datasets)}
        if then != now:
            raise DimwamError(f"--resume: {out} was trained with other settings ({config_difference(then, now)}); "
                              "resume with the same options (--preset, --memory, --set) or train into a new --out")
        load_weights(model, out)
        try:
            state = torch.load(out / "state.pt", weights_only=False)
            opt.load_state_dict(state["optimizer"])
            start = int(state["step"])
        except Exception as exc:  # noqa: BLE001 - torch.load raises many types for a damaged file
            raise damaged_checkpoint(out / "state.pt", f"cannot be read ({type(exc).__name__}: {exc})") from None
        metrics = read_json(out / "metrics.jsonl", lines=True)
    elif out.exists() and any(out.iterdir()) and not resume:
        raise DimwamError(f"{out} exists and is not empty; pass --resume to continue it or choose another --out")
    model.to(dev)
    net = _LossModule(model)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(net, find_unused_parameters=True)
    model.train()
    S = preset.model.objective.segments
    last_good = start
    if on_plan is not None:
        on_plan(max(total_steps - start, 0))
    row = metrics[-1] if metrics else {}
    for step in range(start, total_steps):
        t0 = time.perf_counter()
        gen = torch.Generator().manual_seed(tc.seed * 1_000_003 + step * 7919 + rank)
        torch.manual_seed(tc.seed * 1_000_003 + step * 7919 + rank)
        for g in opt.param_groups:
            g["lr"] = lr_at(step, tc.lr, tc.warmup, tc.lr_schedule, total_steps)
        opt.zero_grad(set_to_none=True)
        sums: dict[str, float] = {}
        segs = 0
        for _ in range(tc.grad_accum):
            batch = batch_windows(episodes, S, tc.batch_size, gen, preset.model.backbone.action_horizon)
            batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in batch.items()}
            with torch.autocast(torch.device(dev).type, dtype=torch.bfloat16, enabled=tc.precision == "bf16"):
                loss, terms = net(batch, gen)
            (loss / tc.grad_accum).backward()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v) / tc.grad_accum
            segs += int((batch["num_frames"] - batch["start"]).sum())
        if not math.isfinite(sums["total"]):
            raise DimwamError(f"the loss became {sums['total']} at step {step}; the last good checkpoint "
                              f"(step {last_good}) is kept in {out}; lower the learning rate (--set train.lr=...) and --resume")
        gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip))
        opt.step()
        dt = time.perf_counter() - t0
        row = {"step": step + 1, **{f"loss_{k}": v for k, v in sums.items()}, "lr": opt.param_groups[0]["lr"],
               "grad_norm": gnorm, "segments_per_s": segs * world / dt, "time_s": dt}
        metrics.append(row)
        if on_step is not None and rank == 0:
            on_step(row)
        if rank == 0 and ((step + 1) % checkpoint_every == 0 or step + 1 == total_steps):
            save_checkpoint(out, model, opt, step + 1, preset, run, metrics)
            last_good = step + 1
    if rank == 0 and metrics:
        plot_losses(metrics, out / "loss.png")
    return row


def plot_losses(metrics: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in metrics[0] if k.startswith("loss_")]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = [m["step"] for m in metrics]
    for k in keys:
        ys = np.array([m.get(k, np.nan) for m in metrics], float)
        w = max(1, len(ys) // 50)
        smooth = np.convolve(ys, np.ones(w) / w, mode="valid")
        ax.plot(steps[w - 1:], smooth, label=k[5:])
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)
