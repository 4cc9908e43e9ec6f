"""Stage two from Python (docs/python.md): train, open a run, evaluate or predict on a split or on
chosen samples, iterate a store as torch batches. A thin layer over what the CLIs call."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from .config import TrainConfig
from .data import StoreData, make_loader
from .loop import FitResult, evaluate, fit as _fit, load_run as _load_run, predictions, to_device
from .models.world import WorldModel


def train(out: str | Path, config: TrainConfig | None = None, resume: bool = False, progress: bool = False,
          **options) -> FitResult:
    """`fit` with a TrainConfig, or its options as keywords (`train("runs/x", store="s.zarr", epochs=5)`)."""
    cfg = config if config is not None else TrainConfig(**{**TrainConfig.defaults(), **options})
    return _fit(cfg.validate(), Path(out), resume=resume, progress=progress, echo=lambda *a: None)


@dataclass
class Run:
    """A trained run opened for use: its config, model (eval mode) and store."""

    path: Path
    config: TrainConfig
    model: WorldModel
    data: StoreData
    device: torch.device

    def evaluate(self, split: str = "test", samples=None) -> dict[str, float]:
        """The paper's metrics (and the loss) on a split, or on the store indices `samples`."""
        res = evaluate(self.model, self.data, split, self.device, self.config, indices=samples)
        return {"samples": res.samples, "loss": res.loss, **res.metrics}

    def predict(self, split: str = "test", samples=None):
        """One row per sample (sample_id, index and the task's columns) as a pandas DataFrame: what
        `thinkjepa-train predict` writes."""
        return predictions(self.model, self.data, self.config, self.device, split, samples).to_pandas()

    def batches(self, split: str = "train", batch_size: int | None = None, shuffle: bool = False):
        """The split as the trainer reads it: dicts of torch tensors on the run's device."""
        ds = self.data.dataset(split)
        loader, _ = make_loader(ds, self.config, shuffle=shuffle, batch_size=batch_size, device=self.device)
        for batch in loader:
            yield to_device(batch, self.device)


    def planner(self, low, high, solver: str = "cem", models: str | None = None, cost: str = "l1", execute: int = 1,
                seed: int = 0, task: str = "", vlm_goal: bool = False, **solver_options):
        """A closed-loop planner over this rollout run (docs/planning.md): `act(frames, actions, goal_image)`
        takes the observations so far ([H, W, 3] uint8 each, the last the current one), the actions executed
        so far and the goal image, and returns the next `execute` actions [execute, A] within [low, high].
        vlm_goal: the VLM also sees the goal image (plan --vlm-goal). solver_options: horizon, samples, iterations, elites (SolverOptions)."""
        import numpy as np

        from .planning.mpc import Planner
        from .planning.options import SolverOptions
        from .planning.solvers import get_solver
        from .planning.worlds import LatentWorld

        world = LatentWorld(self, models=models, cost=cost, vlm_goal=vlm_goal)
        low, high = np.asarray(low, np.float32).reshape(-1), np.asarray(high, np.float32).reshape(-1)
        if low.shape != (world.action_dim,) or high.shape != low.shape:
            from thinkjepa_cache.infra.errors import UserError

            raise UserError(f"action bounds of shape {low.shape}; the run's actions have {world.action_dim} values")
        world.task_text = task
        opts = SolverOptions(**solver_options)
        world.check_horizon(opts.horizon)
        return Planner(world, get_solver(solver, opts), low, high, execute=execute, seed=seed)


def load_run(path: str | Path, checkpoint: str | None = None, store: str | None = None, device: str = "cpu") -> Run:
    """A run folder written by `fit` (or `import-release`): checkpoint best | last (default: its --select)."""
    from thinkjepa_cache.infra.devices import pick_device

    dev = pick_device(device)
    model, data, cfg = _load_run(Path(path), checkpoint, dev, store)
    return Run(Path(path), cfg, model, data, dev)


__all__ = ["FitResult", "Run", "TrainConfig", "load_run", "train"]
