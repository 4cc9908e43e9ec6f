"""`thinkjepa-cache`: stage one. One module per command; errors print one line and exit 2 (--debug: traceback)."""

from __future__ import annotations

from ..infra.errors import run_cli

from . import build, collect, import_release, manifest, merge, prompt_baseline, simulate, store_tools  # noqa: F401  (each command attaches itself to `app`)
from .app import app


def main() -> None:
    run_cli(app)
