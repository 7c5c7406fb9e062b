"""`dimwam encode`: visual latents for every stored camera frame (issue 5)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from tqdm import tqdm

from stages.progress import Progress


def encode(
    dirs: List[Path] = typer.Argument(..., help="Collection dirs (holding dataset.zarr) to encode."),
    preset: str = typer.Option("default", "--preset", help="debug | default | paper (encoder fitting steps)."),
    encoder: Optional[Path] = typer.Option(None, "--encoder", help="Reuse this fitted encoder dir instead of fitting one."),
    force: bool = typer.Option(False, "--force", help="Refit (without --encoder) and re-encode even if latents exist."),
):
    """Fit (or reuse) the frozen image autoencoder and write latents into each dataset.

    Reads: DIR/dataset.zarr images. Writes: the `latent` frame array and `encoder_id` into DIR/dataset.zarr, and
    the fitted encoder to DIR/encoder/ (first DIR) unless --encoder is given. Re-running is a no-op.
    """
    from pipeline.dataset import open_stores
    from pipeline.encode import encode_datasets

    total = sum(s.n_frames for s in open_stores(dirs, need_latents=False))
    with Progress(0, "fit encoder", "step") as fitting, Progress(total, "encode", "frame") as progress:
        def fit_progress(step: int, steps: int, mse: float) -> None:
            if fitting.bar is None:  # opened only when an encoder is fitted (not with --encoder or on a rerun)
                fitting.plan(steps, total=steps)
            fitting.advance(to=step, postfix={"mse": f"{mse:.4f}"})
            if step == steps:
                fitting.bar.close()

        encode_datasets(dirs, preset=preset, encoder=encoder, force=force, progress=progress.advance, log=tqdm.write,
                        on_plan=progress.plan, fit_progress=fit_progress)
