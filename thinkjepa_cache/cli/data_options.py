"""Options that name a dataset, shared by manifest, build and prompt-baseline."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

Dataset = Annotated[str, typer.Option(help="Dataset name (a pipeline in pipelines/) or a pipeline .toml.")]
Root = Annotated[Optional[Path], typer.Option(help="Dataset folder (default: the pipeline's data folder or $THINKJEPA_DATA_<NAME>).")]
Manifest = Annotated[Optional[Path], typer.Option(help="Manifest file; default <root>/manifest.parquet, else walk the root.")]
Models = Annotated[Optional[str], typer.Option(help="paper | tiny | DIR (default: the pipeline's).")]
ExtraRoots = Annotated[Optional[list[Path]], typer.Option("--extra-root", help="A folder outside --root that manifest paths may point into (repeatable); any other path outside the root is refused.")]
