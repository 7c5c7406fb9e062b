"""`dimwam analyze`: the figures of a replay run (docs/design.md, "Evaluation";
paper "Cross-Bank Behavior Analysis")."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def analyze(
    run: Path = typer.Argument(..., help="A replay output dir (the --out of `dimwam replay`)."),
    bag: Optional[List[Path]] = typer.Option(None, "--bag", help="Rollout bag(s) to draw the memory figures of "
                                             "(default: the first successful rollout of each model and task)."),
):
    """Plot retained memory events per bank over task progress, a PCA of event tokens by bank, and success
    per task and model.

    Reads: RUN/results.json (or RUN/rollouts.jsonl) and the rollout bags under RUN/bags/<model>/.
    Writes: RUN/figures/success.png, RUN/figures/events_<model>_<task>_<seed>.png and
    RUN/figures/pca_<model>_<task>_<seed>.png. Models without memory get no memory figures (a note says so).
    """
    from pipeline.analysis import analyze as run_analysis

    written, notes = run_analysis(run, bag)
    for note in notes:
        typer.echo(f"note: {note}", err=True)
    for path in written:
        typer.echo(str(path))
