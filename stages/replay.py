"""`dimwam replay`: closed-loop evaluation of checkpoints, and of any policy (`--policy`, issue 25), on held-out
seeds (issue 6)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from stages.progress import Progress


def replay(
    ckpts: Optional[List[Path]] = typer.Argument(None, help="Checkpoint dirs; several give a side-by-side "
                                                 "comparison (none: only the --policy ones)."),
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
    policy: Optional[List[str]] = typer.Option(None, "--policy", help="An external policy, module:factory (module "
                                               "importable from the working directory or PYTHONPATH; "
                                               "docs/external_policy.md); repeat it; evaluated beside the "
                                               "checkpoints."),
    name: Optional[List[str]] = typer.Option(None, "--name", help="The model name of each --policy in the tables "
                                             "and OUT/bags/<name>/ (default: the module's last part)."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="Run the --policy rollouts in the env this "
                                           "dataset was collected with (cameras, image size, frame stride): the "
                                           "images the policy was trained on."),
    preset: Optional[str] = typer.Option(None, "--preset", help="Without --dataset: the --policy env takes this "
                                         "preset's cameras, image size and frame stride (default: `default`)."),
    handover: Optional[str] = typer.Option(None, "--handover", help="Handover evaluation: the task's scripted "
                                           "expert drives up to this point while the policy watches, then the "
                                           "policy takes over: `decision` (where the evidence has left the local "
                                           "window: the choice measures memory) or `stage:N` (after N stages, "
                                           "earlier: labelled so in the tables). Tabulated apart from full runs."),
):
    """Run each checkpoint's policy closed-loop from held-out seeds and tabulate SR, SSR and choice accuracy.

    External policies (`--policy module:factory`, docs/external_policy.md) run through the same rollouts,
    bags and tables, beside the checkpoints or alone, in the env of `--dataset` (else of `--preset`).

    Reads: checkpoints (and their encoder), --policy modules. Writes: one rosbag2 per rollout under
    OUT/bags/<model>/ with the demonstration topics plus /prediction/*, /memory/*, /progress (a --policy:
    /prediction/action, /policy/* as it logs them); OUT/rollouts.jsonl (raw outcomes, resumable);
    OUT/results.md, results.csv, results.json (tables shaped like the paper's Tables II-IV), over every task
    these model names have rollouts for in OUT: per-task checkpoints in same-named dirs (ckpt/TASK/dimwam)
    replayed one task at a time into one OUT give the suite table.
    """
    from pipeline.errors import DimwamError
    from pipeline.evaluate import check_checkpoint, check_max_steps, check_seeds, evaluate, outcome_rows
    from pipeline.results import write_results
    from pipeline.seeds import eval_seeds, rank_world
    from pipeline.tasks import resolve_tasks

    ckpts = list(ckpts or [])
    specs = resolve_policies(policy or [], name or [], ckpts, dataset, preset, steps_video=steps_video,
                             steps_action=steps_action, skip_video=skip_video, action_history=action_history,
                             encoder=encoder, allow_other_task=allow_other_task, noise_scale=noise_scale != 1.0)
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
    names = [c.resolve().name for c in ckpts] + [n for _, n in specs]
    if len(set(names)) != len(names):
        raise DimwamError(f"model names must differ ({', '.join(names)}): checkpoint dir names and --name name the "
                          "models in the tables; rename one or give --name")
    policy_env = None
    if specs:
        from pipeline.external import env_config_for

        policy_env = env_config_for(dataset, preset)
    check_max_steps(max_steps)
    if not noise_scale >= 0:
        raise DimwamError(f"--noise-scale must be >= 0 (1 samples the model, 0 is deterministic), got {noise_scale}")
    for c in ckpts:
        check_seeds(check_checkpoint(c, tasks, allow_other_task, encoder), seeds)
    wins: dict[str, list] = {}  # this run's rollouts, per model
    with Progress(len(names) * len(tasks) * len(seeds), "replay", "rollout") as progress:
        def tick(info):
            wins.setdefault(info["model"], []).append(info["success"])
            progress.advance(postfix={m: f"{sum(w)}/{len(w)}" for m, w in wins.items()})

        outcomes = evaluate(ckpts, names, tasks, seeds, out, workers, steps_video, steps_action, skip_video,
                            write_bags=not no_bags, on_rollout=tick, max_steps=max_steps, encoder=encoder,
                            noise_scale=noise_scale, action_history=action_history, on_plan=progress.plan,
                            binary_gripper=binary_gripper, handover=handover, policies=specs,
                            policy_env=policy_env)
    # the tables cover every task these model names were evaluated on in OUT (one replay per task builds a
    # suite table, as the paper's Table II), on this run's seeds
    keep = [o for o in outcomes if o["model"] in names and o["seed"] in set(seeds)]  # full and handover runs
    write_results(out, outcome_rows(keep))
    typer.echo((out / "results.md").read_text())


def resolve_policies(policies: list[str], names: list[str], ckpts: list[Path], dataset, preset, **ckpt_options):
    """[(PolicySpec, model name)] for the --policy options, each factory imported once here so that a wrong spec
    fails before any rollout; `ckpt_options` are the checkpoint-only options, True where given."""
    from pipeline.errors import DimwamError

    if not policies:
        if not ckpts:
            raise DimwamError("nothing to evaluate: give checkpoint dirs, or --policy module:factory")
        for flag, value in (("--name", names), ("--dataset", dataset), ("--preset", preset)):
            if value:
                raise DimwamError(f"{flag} applies to --policy rollouts, and none is given; checkpoints run in the "
                                  "env they were trained with")
        return []
    if not ckpts:
        given = [k for k, v in ckpt_options.items() if v not in (None, False)]
        if given:
            flag = "--" + given[0].replace("_", "-")
            raise DimwamError(f"{flag} is a checkpoint option, and only --policy is given (an external policy "
                              "samples itself); drop it")
    from pipeline.external import MODEL_NAME, PolicySpec

    specs = [PolicySpec.parse(p) for p in policies]
    if names and len(names) != len(specs):
        raise DimwamError(f"{len(names)} --name for {len(specs)} --policy; give one --name per --policy, in order")
    names = names or [s.default_name for s in specs]
    for n in names:
        if not MODEL_NAME.match(n):
            raise DimwamError(f"--name {n!r}: a model name is a dir name, use letters, digits, '_', '.' and '-'")
    for s in specs:
        s.load()
    return list(zip(specs, names))
