"""`dimwam info`: what a dataset holds, and whether it is intact (issue 2)."""
from __future__ import annotations

import json
from pathlib import Path

import typer


def info(
    path: Path = typer.Argument(..., help="A collection dir (with dataset.zarr and bags/) or a dataset.zarr."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON object instead of text."),
    deep: bool = typer.Option(False, "--deep", help="Also decode every chunk of the dataset and every bag "
                              "(checksums, MCAP chunks, message counts), not only check that they are present."),
):
    """Summarise and verify a dataset: episodes, frames, tasks, success rate, seeds, cameras, latents.

    Reads: DIR/dataset.zarr (and DIR/bags/ to check every episode's bag is complete). Checks that every chunk
    the committed episodes need exists (a listing) and, with --deep, that it decodes. Writes nothing.
    Exits 1 when verification finds problems; `dimwam collect --repair DIR` re-collects damaged episodes.
    """
    from pipeline.collect import BAGS_NAME, STORE_NAME
    from pipeline.errors import DimwamError
    from pipeline.store import EpisodeStore

    store_path = path / STORE_NAME if (path / STORE_NAME).exists() else path
    if not store_path.exists():
        raise DimwamError(f"{path} does not exist; give a directory written by `dimwam collect`")
    store = EpisodeStore.open(store_path)
    bags = store_path.parent / BAGS_NAME
    try:
        s = store.summary(bags_dir=bags if bags.exists() else None, deep=deep)
    except DimwamError:
        raise
    except Exception as exc:  # noqa: BLE001 - a junk chunk fails inside zarr's codecs with many exception types
        raise DimwamError(f"{store_path} is damaged: an array cannot be read ({type(exc).__name__}: {exc}); "
                          "re-create it with `dimwam collect`".replace("\n", " ")) from None
    if as_json:
        typer.echo(json.dumps(s))
    else:
        rate = "n/a" if s["episodes"] == 0 else f"{s['success_rate']:.1%}"
        seeds = s["seeds"]
        span = f"{min(seeds)}..{max(seeds)}" if seeds else "none"
        typer.echo(f"dataset   {store_path}")
        typer.echo(f"episodes  {s['episodes']}  (steps {s['steps']}, frames {s['frames']})")
        typer.echo("tasks     " + ", ".join(f"{t} ×{n}" for t, n in s["tasks"].items()))
        typer.echo(f"success   {rate}")
        for t, counts in s["answers"].items():
            typer.echo(f"answers   {t}: " + ", ".join(f"{v} ×{n}" for v, n in counts.items())
                       + ("  (--balance)" if s["balance"] else ""))
        typer.echo(f"seeds     {span} ({len(set(seeds))} distinct)")
        typer.echo(f"cameras   {', '.join(s['cameras'])}")
        typer.echo(f"latents   {'yes, encoder ' + str(s['encoder_id']) if s['has_latents'] else 'no (run `dimwam encode`)'}")
        if s["stale_latents"]:
            typer.echo(f"          stale for repaired episodes {s['stale_latents']} (run `dimwam encode {path}`)")
        unchecked = s["unchecked_arrays"]
        typer.echo("checksums " + ("crc32c on every chunk" if not unchecked else
                                   f"none on {len(unchecked)} arrays ({', '.join(unchecked[:3])}{', ...' if len(unchecked) > 3 else ''}; "
                                   f"written before dimwam checksummed its chunks): rewrite them with "
                                   f"`dimwam collect --repair {path}`"))
        typer.echo(("verify    " if deep else "verify    (presence; --deep decodes) ")
                   + ("ok" if not s["problems"] else f"{len(s['problems'])} problem(s)"))
        for p in s["problems"]:
            typer.echo(f"  - {p}")
    if s["problems"]:
        raise typer.Exit(1)
