"""`dimwam results`: the tables of several replay runs merged into one (docs/design.md, "Evaluation")."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def results(
    sources: List[Path] = typer.Argument(..., help="Replay output dirs (the --out of `dimwam replay`) or their "
                                         "rollouts.jsonl files."),
    out: Path = typer.Option(..., "--out", "-o", help="Output dir: OUT/rollouts.jsonl, OUT/results.{md,csv,json}."),
    by_source: bool = typer.Option(False, "--by-source", help="Name each model after its run (dimwam@RUN), to set "
                                   "trainings of the same models side by side (e.g. training seeds)."),
    pool: bool = typer.Option(False, "--pool", help="Also the tables over each model's runs (MODEL@RUN, e.g. from "
                              "--by-source): every run's rollouts in one cell, beside each run's rate."),
    task: Optional[List[str]] = typer.Option(None, "--task", help="Keep only this task's rollouts (repeatable)."),
    handover: Optional[str] = typer.Option(None, "--handover", help="Keep only the rollouts of this handover point "
                                           "(`decision`, `stage:N`; `none`: the full-task rollouts)."),
):
    """Merge the rollouts of several `dimwam replay` runs and write the tables over all of them.

    For a suite evaluated task by task, over sessions or on several machines: each run's rollouts.jsonl is
    small, so it can be kept (docs/runs/ in this repository) and the suite table rebuilt from the kept files.
    A rollout (model, task, seed) found in two sources must be the same record; a model name must mean one
    checkpoint per task. OUT may be one of the sources (it is read before it is rewritten); an OUT holding
    rollouts that are not among the sources is refused, never replaced. With --by-source the same model name may
    come from several runs (each its own training): models are renamed MODEL@RUN, RUN the source's dir name;
    --pool then opens the tables with each model's runs pooled (n = runs x rollouts), each run's rate beside it.

    Reads: SOURCE/rollouts.jsonl. Writes: OUT/rollouts.jsonl (the merged records) and OUT/results.{md,csv,json}
    (as `dimwam replay`). Rollout bags are not copied: `dimwam analyze` wants the replay dir itself.
    """
    from pipeline.evaluate import merge_runs

    if handover not in (None, "none"):
        from pipeline.handover import Handover

        handover = Handover.parse(handover).point
    records = merge_runs(sources, out, by_source=by_source, tasks=task or None,
                         handover=None if handover == "none" else handover, filter_handover=handover is not None,
                         pool=pool)
    typer.echo(f"{len(records)} rollouts from {len(sources)} source(s) -> {out}", err=True)
    typer.echo((out / "results.md").read_text())
