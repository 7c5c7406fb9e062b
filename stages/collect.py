"""`dimwam collect`: scripted demonstrations → ROS 2 bags + a zarr dataset (docs/design.md, "Product and layout";
issue 2)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from dimwam import observation
from pipeline.seeds import balanced_seeds, rank_world, train_seeds
from stages.progress import Progress


def collect(
    task: Optional[List[str]] = typer.Option(None, "--task", "-t", help="Task name; repeat it, or `all`."),
    episodes: Optional[int] = typer.Option(None, "--episodes", "-n", help="Episodes per task (before sharding by rank)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Output dir: writes OUT/bags/<task>_<seed>/ and OUT/dataset.zarr."),
    seed: int = typer.Option(0, "--seed", help="First demonstration seed (seeds >= 1,000,000 are reserved for evaluation)."),
    workers: int = typer.Option(2, "--workers", "-w", help="Parallel simulator processes (0: in this process)."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted collection in OUT to exactly N episodes."),
    image_size: int = typer.Option(observation.IMAGE_SIZE, "--image-size", help="Camera resolution in pixels (square)."),
    cameras: str = typer.Option(",".join(observation.CAMERAS), "--cameras", help="Comma-separated cameras: head, front, wrist."),
    frame_stride: int = typer.Option(observation.FRAME_STRIDE, "--frame-stride", help="Render one frame every this many control steps."),
    balance: bool = typer.Option(False, "--balance", help="Choose seeds from --seed upward so that every answer "
                                 "(memory value) has an equal share of each task's episodes."),
    repair: Optional[Path] = typer.Option(None, "--repair", help="Re-collect, in place and from their seeds, the "
                                          "episodes of this collection dir whose chunks or bags are damaged "
                                          "(see `dimwam info --deep`); then `dimwam encode` redoes their latents."),
):
    """Run the scripted expert of each task and record every episode.

    Reads: task names and seeds. Writes: one rosbag2 (MCAP) directory per episode under OUT/bags and one zarr
    dataset OUT/dataset.zarr (images, joints, actions, stages, memory metadata). With RANK/WORLD_SIZE set
    (torchrun, Slurm arrays) each rank collects its share of the seeds into OUT/rank<r>/.
    """
    from pipeline.collect import collect as run
    from pipeline.errors import DimwamError
    from pipeline.tasks import resolve_tasks, task_class
    from pipeline.tasks.base import EnvConfig

    if repair is not None:
        return _repair(repair, workers)
    if not task or episodes is None or out is None:
        raise DimwamError("collect needs --task, --episodes and --out (or --repair DIR to repair a collection)")

    tasks = resolve_tasks(task)
    rank, world = rank_world()
    if balance:
        seeds = {t: balanced_seeds(episodes, seed, task_class(t).value_for_seed, task_class(t).memory_values(),
                                   rank, world) for t in tasks}
    else:
        seeds = dict.fromkeys(tasks, train_seeds(episodes, seed, rank, world))
    if world > 1:
        out = out / f"rank{rank}"
    env_config = EnvConfig(cameras=tuple(c.strip() for c in cameras.split(",") if c.strip()),
                           image_size=image_size, frame_stride=frame_stride).to_dict()
    wins = []  # this run's episodes
    with Progress(sum(map(len, seeds.values())), "collect", "ep") as progress:
        def tick(info):
            wins.append(info["success"])
            progress.advance(postfix={"task": info["task"], "seed": info["seed"],
                                      "success": f"{sum(wins)}/{len(wins)}"})

        store = run(out, seeds, env_config, workers=workers, resume=resume, on_episode=tick,
                    on_plan=progress.plan, balance=balance)
    s = store.summary()
    typer.echo(f"{out}: {s['episodes']} episodes, {s['steps']} steps, {s['frames']} frames, "
               f"success {s['success_rate']:.0%}")


def _repair(out: Path, workers: int) -> None:
    from pipeline.collect import repair

    with Progress(0, "repair", "ep") as progress:
        report = repair(out, workers=workers, on_plan=lambda n: progress.plan(n, total=n),
                        on_episode=lambda info: progress.advance(postfix={"task": info["task"], "seed": info["seed"]}))
    n = len(report["episodes"])
    typer.echo(f"{out}: {n} episodes re-collected" + (f" ({report['identical']} with unchanged info)" if n else
                                                     " (nothing damaged)")
               + (f"; checksums added to {len(report['checksums_added'])} arrays" if report["checksums_added"] else "")
               + (f"; latents stale for {len(report['stale_latents'])} episodes: run `dimwam encode {out}`"
                  if report["stale_latents"] else ""))
