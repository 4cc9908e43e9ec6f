"""The Typer app of `thinkjepa-train`, which every command module attaches to."""

from __future__ import annotations

import typer

from thinkjepa_cache.infra.version_option import add_version_option

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None,
                  help="Stage two of thinkjepa: train the VLM-guided predictor and task heads from a stage-one store.")

add_version_option(app, "thinkjepa-train")
