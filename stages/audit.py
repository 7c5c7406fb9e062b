"""`dimwam audit`: the paper's protocol audit (Table I) from a dataset's episode metadata (issue 6)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from dimwam import observation


def audit(
    path: Path = typer.Argument(..., help="A collection dir (with dataset.zarr) or a dataset.zarr."),
    cameras: str = typer.Option(",".join(observation.CAMERAS), "--cameras", help="Comma-separated camera set to audit."),
    window: int = typer.Option(observation.WINDOW, "--window", help="Local window, in frames."),
    stride: Optional[int] = typer.Option(None, "--stride", help="Control steps between the window's frames "
                                         "[default: the dataset's frame stride x the task's input-frame stride]."),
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
    tasks = {i["task"] for i in infos}
    leaks = {t: task_class(t).leaking_cameras for t in tasks}
    by_design = {t for t in tasks if task_class(t).evidence_in_window}  # e.g. press_twice's ceiling effect
    if stride is None:  # the window as the model sees it: one frame every frame_stride x TMC_STRIDE[tmc] steps
        fs = int(store.attrs["frame_stride"])
        stride = {i["task"]: fs * observation.TMC_STRIDE[i["tmc"]] for i in infos}
    rows = run(infos, cams, window, stride, leaks, by_design)
    typer.echo(json.dumps(rows) if as_json else audit_markdown(rows))
