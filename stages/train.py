"""`dimwam train`: DiM-WAM or one of its baselines/ablations on encoded datasets (issue 5)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from stages.progress import Progress


def train(
    dirs: List[Path] = typer.Argument(..., help="Encoded collection dirs (holding dataset.zarr with latents)."),
    out: Path = typer.Option(..., "--out", "-o", help="Checkpoint dir to write."),
    preset: str = typer.Option("default", "--preset", help="debug | default | paper."),
    model: str = typer.Option("wam", "--model", help="wam (the world action model: DiM-WAM, its baseline and "
                              "ablations) | bc (the behaviour-cloning reference: no memory, the same 30-frame window, "
                              "a regressed action chunk; its own optimiser settings, dimwam/config.py BC_TRAIN)."),
    memory: Optional[str] = typer.Option(None, "--memory", help="none (the LingBot-VA baseline) | 1x32 | 4x8 | 8x12; "
                                         "default: the preset's own (8x12 for default and paper)."),
    no_progress_head: bool = typer.Option(False, "--no-progress-head", help="Ablation: drop the progress objective."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Optimiser steps (default: the preset's)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
    checkpoint_every: int = typer.Option(200, "--checkpoint-every", help="Steps between checkpoints."),
    set_: List[str] = typer.Option([], "--set", help="Change one preset field, PATH=VALUE (repeatable), e.g. "
                                   "model.backbone.patch=2, train.lr=1e-4, model.objective.skip_video_prob=0.5; "
                                   "recorded in the checkpoint, needed again for --resume."),
):
    """Train the world action model with memory carried from each episode's first segment.

    Reads: DIR/dataset.zarr latents and actions. Writes: OUT/weights.safetensors, OUT/config.json (resolved
    preset, datasets, encoder id), OUT/state.pt (optimizer), OUT/metrics.jsonl (per-step losses, lr,
    segments/s) and OUT/loss.png. Runs under torchrun (DDP) unchanged.
    """
    from pipeline.train_run import prepare

    p, episodes, run = prepare(dirs, preset, memory, not no_progress_head, set_, model)
    from pipeline.training import train as run_training

    total = steps if steps is not None else p.train.steps
    with Progress(total, f"train {'bc' if model == 'bc' else memory or 'preset memory'}", "step") as progress:
        def tick(row):
            progress.advance(postfix={"loss": f"{row['loss_total']:.3f}", "seg_s": f"{row['segments_per_s']:.0f}"},
                             to=row["step"])

        last = run_training(out, p, episodes, run, steps=steps, resume=resume, checkpoint_every=checkpoint_every,
                            on_step=tick, on_plan=progress.plan)
    if last:
        typer.echo(f"{out}: step {last['step']}, loss {last['loss_total']:.4f}")
