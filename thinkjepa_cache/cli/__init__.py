"""`thinkjepa-cache`: stage one. One module per command; errors print one line and exit 2 (--debug: traceback)."""

from __future__ import annotations

import typer

from ..errors import run_cli

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None,
                  help="Stage one of thinkjepa: sample clips, run frozen V-JEPA 2 and Qwen3-VL once, cache features in Zarr.")


def _register() -> None:
    from . import build, collect, import_release, manifest, prompt_baseline, simulate, store_tools  # noqa: F401  (commands attach to `app`)


_register()


def main() -> None:
    run_cli(app)
