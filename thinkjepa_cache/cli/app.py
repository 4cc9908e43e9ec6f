"""The Typer app of `thinkjepa-cache`, which every command module attaches to."""

from __future__ import annotations

import typer

from ..infra.version import __version__

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None,
                  help="Stage one of thinkjepa: sample clips, run frozen V-JEPA 2 and Qwen3-VL once, cache features in Zarr.")


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"thinkjepa-cache {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                       help="Print the installed version and exit.")) -> None:
    """The app's options before any command (--version)."""
