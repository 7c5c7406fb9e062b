"""The `dimwam` command line: one Typer app, one command per stage (docs/design.md, "Product and layout").

Each stage lives in its own module under `stages/` and is registered here; the stage modules parse
options, build library objects, drive progress bars and call into `pipeline/` and `dimwam/`.
A `DimwamError` anywhere becomes one line on stderr and exit code 2, never a traceback.
"""
from __future__ import annotations

import sys

import typer

from pipeline.errors import DimwamError

app = typer.Typer(
    name="dimwam",
    help="DiM-WAM: memory-task demonstrations in robosuite, a world action model with "
    "Diverse Historical Event Memory, and closed-loop evaluation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# The documented commands, in pipeline order; tests/test_cli.py checks the app exposes exactly these.
COMMANDS = ("collect", "encode", "train", "replay", "info", "audit", "analyze", "results", "export")


def _register() -> None:
    import importlib

    for name in COMMANDS:
        module = importlib.import_module(f"stages.{name}")
        app.command(name)(getattr(module, name))


_register()


def _quiet_abandoned_reads() -> None:
    """After a failed zarr read (a junk chunk), zarr leaves the read's sibling chunk tasks pending; when the
    interpreter exits, asyncio logs "Task was destroyed but it is pending!" and the never-started coroutines
    warn "coroutine 'concurrent_map.<locals>.run' was never awaited" (timing-dependent: seen about once in
    ten loaded runs). A third form: a pending coroutine finalized after zarr's loop closed reports "Exception
    ignored in: <coroutine ...> RuntimeError: Event loop is closed" through sys.unraisablehook (CI, stop 35).
    All would land below the one-line error; nothing is left to clean up, so silence them: once the error is
    printed, nothing the interpreter's teardown reports is the user's to act on."""
    import logging
    import warnings

    sys.unraisablehook = lambda unraisable: None

    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    warnings.filterwarnings("ignore", message=r"coroutine .* was never awaited", category=RuntimeWarning)


def main() -> None:
    try:
        app()
    except DimwamError as err:
        _quiet_abandoned_reads()
        typer.echo(f"error: {err}", err=True)
        sys.exit(2)
