"""The `dimwam` command line (Typer): thin stages over pipeline/. `stages.cli.app` is the Typer app,
`stages.cli.main` the console entry point; each stage module holds one command.

Public names, imported on first use: app, main (cli.py)."""
from dimwam.exports import lazy_exports

_EXPORTS = {"app": "stages.cli", "main": "stages.cli"}
__all__ = sorted(_EXPORTS)

__getattr__ = lazy_exports("stages", _EXPORTS)
