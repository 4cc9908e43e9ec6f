"""What the commands over a trained run share: the options that name it (opening it is `Run.open`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

RunDir = Annotated[Path, typer.Option("--run", help="Run folder written by `fit`.")]
Split = Annotated[str, typer.Option(help="train | val | test | all")]
Checkpoint = Annotated[Optional[str], typer.Option(help="best | last (default: the run's --select).")]
Store = Annotated[Optional[str], typer.Option(help="Another store of the same layout, a path or an fsspec URL (default: the run's).")]
Device = Annotated[str, typer.Option(help="auto | cpu | cuda[:N]")]
Trackers = Annotated[bool, typer.Option(help="Also log into the trackers the run's `fit --tracker` started (same tracker runs).")]

