"""`dimwam replay`: closed-loop evaluation of checkpoints on held-out seeds (issue 6)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from stages.progress import Progress


def replay(
    ckpts: List[Path] = typer.Argument(..., help="Checkpoint dirs; several give a side-by-side comparison."),
    task: List[str] = typer.Option(..., "--task", "-t", help="Task name; repeat it, or `all`."),
    episodes: int = typer.Option(..., "--episodes", "-n", help="Rollouts per task and checkpoint."),
    out: Path = typer.Option(..., "--out", "-o", help="Output dir: OUT/bags/<model>/, OUT/results.{md,csv,json}."),
    seed: int = typer.Option(0, "--seed", help="Offset of the evaluation seeds (they start at 1,000,000)."),
    workers: int = typer.Option(2, "--workers", "-w", help="Parallel rollout processes (0: in this process)."),
    steps_video: Optional[int] = typer.Option(None, "--steps-video", help="Euler steps for the imagined frame."),
    steps_action: Optional[int] = typer.Option(None, "--steps-action", help="Euler steps for the action chunk."),
    skip_video: Optional[bool] = typer.Option(None, "--skip-video/--no-skip-video", help="Do not denoise the video at "
                                              "test time, the actions do not see an imagined frame (Fast-WAM; "
                                              "default: only for models trained with "
                                              "model.objective.skip_video_prob=1)."),
    noise_scale: float = typer.Option(1.0, "--noise-scale", help="Sampling temperature: the initial noise of the "
                                      "frame and the action chunk is multiplied by this (0: deterministic chunks)."),
    action_history: Optional[bool] = typer.Option(None, "--action-history/--no-action-history", help="Whether the "
                                                  "predictions see the executed actions (default: yes, unless the "
                                                  "model was trained with model.objective.action_history_dropout=1)."),
    binary_gripper: bool = typer.Option(True, "--binary-gripper/--continuous-gripper", help="Execute the predicted "
                                        "gripper command as its sign, -1 (open) or +1 (closed), the binary gripper "
                                        "of the action space the demonstrations use; --continuous-gripper sends the "
                                        "predicted value as it is (as rollouts did before this option)."),
    allow_other_task: bool = typer.Option(False, "--allow-other-task", help="Evaluate on tasks the checkpoint was not trained on."),
    encoder: Optional[Path] = typer.Option(None, "--encoder", help="Encoder dir, if it moved since training."),
    no_bags: bool = typer.Option(False, "--no-bags", help="Do not write rollout bags (faster)."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Cap each rollout at this many control steps "
                                            "(default: the task's horizon)."),
    handover: Optional[str] = typer.Option(None, "--handover", help="Handover evaluation: the task's scripted "
                                           "expert drives up to this point while the policy watches, then the "
                                           "policy takes over: `decision` (where the evidence has left the local "
                                           "window: the choice measures memory) or `stage:N` (after N stages, "
                                           "earlier: labelled so in the tables). Tabulated apart from full runs."),
):
    """Run each checkpoint's policy closed-loop from held-out seeds and tabulate SR, SSR and choice accuracy.

    Reads: checkpoints (and their encoder). Writes: one rosbag2 per rollout under OUT/bags/<model>/ with the
    demonstration topics plus /prediction/*, /memory/*, /progress; OUT/rollouts.jsonl (raw outcomes, resumable);
    OUT/results.md, results.csv, results.json (tables shaped like the paper's Tables II-IV), over every task
    these model names have rollouts for in OUT: per-task checkpoints in same-named dirs (ckpt/TASK/dimwam)
    replayed one task at a time into one OUT give the suite table.
    """
    from pipeline.errors import DimwamError
    from pipeline.evaluate import check_checkpoint, check_max_steps, check_seeds, evaluate, outcome_rows
    from pipeline.results import write_results
    from pipeline.seeds import eval_seeds, rank_world
    from pipeline.tasks import resolve_tasks

    tasks = resolve_tasks(task)
    if handover is not None:
        from pipeline.handover import Handover
        from pipeline.tasks import task_class

        point = Handover.parse(handover)
        for t in tasks:
            point.check_task(task_class(t))
        handover = point.point
    rank, world = rank_world()
    seeds = eval_seeds(episodes, seed, rank, world)
    if world > 1:
        out = out / f"rank{rank}"
    names = [c.resolve().name for c in ckpts]
    if len(set(names)) != len(names):
        raise DimwamError("checkpoint directory names must differ: they name the models in the tables; rename one")
    check_max_steps(max_steps)
    if not noise_scale >= 0:
        raise DimwamError(f"--noise-scale must be >= 0 (1 samples the model, 0 is deterministic), got {noise_scale}")
    for c in ckpts:
        check_seeds(check_checkpoint(c, tasks, allow_other_task, encoder), seeds)
    wins: dict[str, list] = {}  # this run's rollouts, per model
    with Progress(len(ckpts) * len(tasks) * len(seeds), "replay", "rollout") as progress:
        def tick(info):
            wins.setdefault(info["model"], []).append(info["success"])
            progress.advance(postfix={m: f"{sum(w)}/{len(w)}" for m, w in wins.items()})

        outcomes = evaluate(ckpts, names, tasks, seeds, out, workers, steps_video, steps_action, skip_video,
                            write_bags=not no_bags, on_rollout=tick, max_steps=max_steps, encoder=encoder,
                            noise_scale=noise_scale, action_history=action_history, on_plan=progress.plan,
                            binary_gripper=binary_gripper, handover=handover)
    # the tables cover every task these model names were evaluated on in OUT (one replay per task builds a
    # suite table, as the paper's Table II), on this run's seeds
    keep = [o for o in outcomes if o["model"] in names and o["seed"] in set(seeds)]  # full and handover runs
    write_results(out, outcome_rows(keep))
    typer.echo((out / "results.md").read_text())
