"""What eval, predict and rollout share: the options that name a trained run, and opening it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

Run = Annotated[Path, typer.Option(help="Run folder written by `fit`.")]
Split = Annotated[str, typer.Option(help="train | val | test | all")]
Checkpoint = Annotated[Optional[str], typer.Option(help="best | last (default: the run's --select).")]
Store = Annotated[Optional[str], typer.Option(help="Another store of the same layout, a path or an fsspec URL (default: the run's).")]
Device = Annotated[str, typer.Option(help="auto | cpu | cuda[:N]")]
Trackers = Annotated[bool, typer.Option(help="Also log into the trackers the run's `fit --tracker` started (same tracker runs).")]


def open_run(run: Path, checkpoint: str | None, store: str | None, device: str):
    """(model, data, config, device) of a trained run, on the chosen device and store."""
    from thinkjepa_cache.infra.devices import pick_device
    from thinkjepa_cache.infra.errors import UserError

    from ..loop import load_run

    if checkpoint not in (None, "best", "last"):
        raise UserError(f"--checkpoint must be best or last, got {checkpoint!r}")
    dev = pick_device(device)
    model, data, cfg = load_run(run, checkpoint, dev, store or None)
    return model, data, cfg, dev
