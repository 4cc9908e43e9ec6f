"""`thinkjepa-train`: stage two. One module per command; errors print one line and exit 2 (--debug: traceback)."""

from __future__ import annotations

import typer

from thinkjepa_cache.errors import run_cli

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None,
                  help="Stage two of thinkjepa: train the VLM-guided predictor and task heads from a stage-one store.")


def _register() -> None:
    from . import evaluate, fit, grid, import_release, plan, predict, render, rollout, slurm, tabulate  # noqa: F401  (commands attach to `app`)


_register()


def main() -> None:
    run_cli(app)
