"""The Python API (docs/python.md): `train` a run, `load_run` one back as a `Run` (evaluate, predict,
batches, rollout, render, planner), with `TrainConfig` the settings of either."""

from __future__ import annotations

from pathlib import Path

from .config.settings import TrainConfig
from .run.trained import Run
from .training.fit import FitResult, fit


def train(out: str | Path, config: TrainConfig | None = None, resume: bool = False, progress: bool = False,
          **options) -> FitResult:
    """`fit` with a TrainConfig, or its options as keywords (`train("runs/x", store="s.zarr", epochs=5)`)."""
    cfg = config if config is not None else TrainConfig(**{**TrainConfig.defaults(), **options})
    return fit(cfg.validate(), Path(out), resume=resume, progress=progress, echo=lambda *a: None)


def load_run(path: str | Path, checkpoint: str | None = None, store: str | None = None, device: str = "cpu") -> Run:
    """A run folder written by `fit` (or `import-release`): checkpoint best | last (default: its --select)."""
    return Run.open(path, checkpoint, store, device)


__all__ = ["FitResult", "Run", "TrainConfig", "load_run", "train"]
