"""`thinkjepa-train`: stage two. One module per command; errors print one line and exit 2 (--debug: traceback)."""

from __future__ import annotations

from thinkjepa_cache.infra.errors import run_cli

from . import evaluate, fit, grid, import_release, plan, predict, render, rollout, slurm, tabulate  # noqa: F401  (each command attaches itself to `app`)
from .app import app


def main() -> None:
    run_cli(app)
