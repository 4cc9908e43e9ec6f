"""The Typer app of `thinkjepa-cache`, which every command module attaches to."""

from __future__ import annotations

import typer

from ..infra.version_option import add_version_option

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None,
                  help="Stage one of thinkjepa: sample clips, run frozen V-JEPA 2 and Qwen3-VL once, cache features in Zarr.")

add_version_option(app, "thinkjepa-cache")
