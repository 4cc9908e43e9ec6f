"""`--version` for both CLIs: the installed distribution's version, printed before any command runs."""

from __future__ import annotations

import typer

from .version import __version__


def add_version_option(app: typer.Typer, prog: str) -> None:
    """Give `app` an eager `--version` that prints `<prog> <version>` and exits 0."""

    def show(value: bool) -> None:
        if value:
            typer.echo(f"{prog} {__version__}")
            raise typer.Exit()

    @app.callback()
    def options(version: bool = typer.Option(False, "--version", callback=show, is_eager=True,
                                             help="Print the installed version and exit.")) -> None:
        """The app's options before any command (--version)."""
