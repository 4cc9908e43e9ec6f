"""The Typer app of `thinkjepa-train`, which every command module attaches to."""

from __future__ import annotations

import typer

from thinkjepa_cache.infra.version import __version__

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None,
                  help="Stage two of thinkjepa: train the VLM-guided predictor and task heads from a stage-one store.")


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"thinkjepa-train {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                       help="Print the installed version and exit.")) -> None:
    """The app's options before any command (--version)."""
