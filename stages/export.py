"""`dimwam export`: a dimwam dataset in another library's format (issue 25; today LeRobot's v3.0)."""
from __future__ import annotations

from pathlib import Path

import typer

from stages.progress import Progress


def export(
    path: Path = typer.Argument(..., help="A collection dir (with dataset.zarr) or a dataset.zarr."),
    out: Path = typer.Option(..., "--out", "-o", help="The new dataset's directory (LeRobotDataset root)."),
    fmt: str = typer.Option("lerobot", "--format", "-f", help="Target format: lerobot (LeRobotDataset v3.0)."),
    include_failed: bool = typer.Option(False, "--include-failed", help="Also export episodes the scripted expert "
                                        "failed (default: only successful ones, as `dimwam train` uses)."),
    lossless: bool = typer.Option(False, "--lossless", help="H.264 RGB at qp 0 (decodes to the stored pixels "
                                  "exactly; slower random access) instead of LeRobot's default AV1 at crf 30."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier export at OUT (it is removed "
                                   "only once the new one is complete)."),
):
    """Write a dataset's episodes in LeRobot's dataset format, to train other policies on the memory tasks.

    Reads: DIR/dataset.zarr. Writes: OUT/meta/{info.json, stats.json, tasks.parquet, episodes/}, OUT/data/ (one
    row per 20 Hz control step: observation.state, action, the task's stage), OUT/videos/observation.images.<cam>/
    (the latest rendered frame at each step) and the memory metadata per episode (dimwam/* columns of
    meta/episodes). Atomic: a killed export leaves nothing at OUT. docs/lerobot.md describes the mapping.
    """
    from pipeline.errors import DimwamError
    from pipeline.export import FORMATS, export_lerobot

    if fmt not in FORMATS:
        raise DimwamError(f"unknown --format {fmt!r}; choose one of {', '.join(FORMATS)}")
    with Progress(0, "export", "episode") as progress:
        s = export_lerobot(path, out, include_failed=include_failed, lossless=lossless, overwrite=overwrite,
                           on_plan=lambda n: progress.plan(n, n), on_episode=progress.advance)
    typer.echo(f"exported {s['episodes']} episodes ({s['rows']} steps, {s['tasks']} tasks) to {s['out']}: "
               f"{s['bytes'] / 1e6:.1f} MB in {s['seconds']:.1f} s")
