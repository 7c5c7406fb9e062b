"""`dimwam audit`: the paper's protocol audit (Table I) from a dataset's episode metadata (issue 6)."""
from __future__ import annotations

import json
from pathlib import Path

import typer


def audit(
    path: Path = typer.Argument(..., help="A collection dir (with dataset.zarr) or a dataset.zarr."),
    cameras: str = typer.Option("head,front", "--cameras", help="Comma-separated camera set to audit."),
    window: int = typer.Option(30, "--window", help="Local window, in frames."),
    stride: int = typer.Option(4, "--stride", help="Control steps between the window's frames."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON rows instead of a Markdown table."),
):
    """Whether the memory evidence is inside the local window at the decision point, per task, and the
    resulting chance level of a memoryless policy. Reads: the dataset's episode metadata. Writes nothing."""
    from pipeline.audit import audit as run, audit_markdown
    from pipeline.dataset import open_stores
    from pipeline.tasks import task_class

    store = open_stores([path], need_latents=False)[0]
    infos = store.infos()
    cams = [c.strip() for c in cameras.split(",") if c.strip()]
    leaks = {t: task_class(t).leaking_cameras for t in {i["task"] for i in infos}}
    rows = run(infos, cams, window, stride, leaks)
    typer.echo(json.dumps(rows) if as_json else audit_markdown(rows))
