"""`Run`: a trained run folder opened for use, the one way in for every command over a run.

`Run.open` reads the run's config and chosen checkpoint, opens its store (or another of the same layout)
and checks it is the store the run was trained on; the methods are what a run does: evaluate, predict,
roll out, render, plan, and record a result in its folder. `eval`, `predict`, `rollout`, `render`,
`plan`, the grids and the Python API (`thinkjepa_train.load_run`) all go through it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from thinkjepa_cache.infra.devices import pick_device
from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.infra.jsonio import write_json
from thinkjepa_cache.store import is_url

from ..config.settings import TrainConfig
from ..data.samples import StoreData, make_loader
from ..planning.mpc import Planner
from ..planning.options import COST, SolverOptions
from ..planning.solvers import get_solver
from ..planning.worlds import LatentWorld
from ..tasks import Task
from ..training import checkpoint as ckpt
from ..training.compute import to_device
from ..training.evaluate import (EvalResult, action_diagnostics, evaluate, evaluate_by, guidance_gain, predictions,
                                  rollout_eval)
from ..training.run_folder import RunFolder
from ..world.model import WorldModel
from .render import render_run


def check_layout(data: StoreData, trained: dict, store: str, run: Path) -> None:
    """Refuse a store whose layout is not the one the run was trained on (its checkpoint's record)."""
    if data.layout.to_dict() != trained:
        raise UserError(f"{store}: its layout differs from the one {run} was trained on")


@dataclass
class Run:
    """A trained run opened for use: its folder, config, model (eval mode), store and device, and the
    checkpoint loaded (best | last)."""

    path: Path
    config: TrainConfig
    model: WorldModel
    data: StoreData
    device: torch.device
    checkpoint: str

    @classmethod
    def open(cls, path: str | Path, checkpoint: str | None = None, store: str | None = None, device="cpu",
             data: StoreData | None = None) -> "Run":
        """A run folder written by `fit` (or `import-release`): `checkpoint` best | last (default: the run's
        --select), over another `store` of the same layout, or over `data`, that store already opened;
        `device` a name (auto | cpu | cuda[:N]) or a torch.device."""
        folder = RunFolder(path)
        which = folder.selected(checkpoint)
        path = folder.path
        dev = device if isinstance(device, torch.device) else pick_device(device)
        doc = folder.record(which)
        cfg = TrainConfig.from_dict(doc["config"])
        if store:
            cfg.store = store
        elif not is_url(cfg.store) and not Path(cfg.store).is_absolute() and not Path(cfg.store).exists():
            raise UserError(f"{path}: the run recorded its store as '{cfg.store}', relative to the folder its fit ran "
                            "in (runs made now record absolute paths); from here, name it: --store PATH")
        cfg.device = str(dev)
        data = data if data is not None else StoreData(cfg)
        trained_on = doc.get("store")
        if not store and isinstance(trained_on, dict) and "build" in trained_on:  # the run's own store, by identity
            now = data.fingerprint
            if (trained_on["build"], trained_on.get("created")) != (now["build"], now["created"]):
                other = "" if trained_on["build"] == now["build"] else " with another build config"
                raise UserError(f"{cfg.store} is not the store {path} was trained on (that one was created "
                                f"{trained_on.get('created')}, this one {now['created']}{other}); "
                                f"to use it anyway, name it: --store {cfg.store}")
        check_layout(data, doc["layout"], cfg.store, path)
        model = WorldModel(cfg, data.layout, data.task).to(dev)
        ckpt.load(path, which, model)
        model.eval()
        return cls(path, cfg, model, data, dev, which)

    @property
    def task(self) -> Task:
        return self.data.task

    def on_store(self, store: str) -> "Run":
        """The same trained model over another store of the same layout (e.g. one stage one just built from new
        clips), without reading the checkpoint again."""
        cfg = replace(self.config, store=store)
        data = StoreData(cfg)
        check_layout(data, self.data.layout.to_dict(), store, self.path)
        return Run(self.path, cfg, self.model, data, self.device, self.checkpoint)

    # ---- evaluating ------------------------------------------------------------------------
    def evaluation(self, split: str = "test", keep: bool = False, indices=None, permute_vlm: int | None = None
                   ) -> EvalResult:
        """One split's (or the store indices') evaluation: metrics, loss, guidance statistics, with keep
        the per-sample outputs (evaluation.evaluate)."""
        return evaluate(self.model, self.data, split, self.device, self.config, keep=keep, permute_vlm=permute_vlm,
                        indices=indices)

    def evaluate(self, split: str = "test", samples=None) -> dict[str, float]:
        """The paper's metrics (and the loss) on a split, or on the store indices `samples`."""
        res = self.evaluation(split, indices=samples)
        return {"samples": res.samples, "loss": res.loss, **res.metrics}

    def guidance_gain(self, split: str, own: dict, seed: int = 0) -> dict | None:
        """The task metric with each sample's own VLM features and with another sample's; None for a model
        that reads none."""
        return guidance_gain(self.model, self.data, split, self.device, self.config, own, seed)

    def evaluate_by(self, split: str, column: str) -> dict:
        """Every metric per value of a per-sample column, and their mean over the groups."""
        return evaluate_by(self.model, self.data, split, self.device, self.config, column)

    def scores(self, split: str, gain: bool = True, by: str | None = None, keep: bool = False) -> tuple[dict, EvalResult]:
        """(eval's record of a split: the metrics row, the guidance gain (with `gain`) and per-group metrics
        (with `by`), the evaluation). What `eval` writes and a grid cell keeps."""
        result = self.evaluation(split, keep=keep)
        metrics = result.row()
        g = self.guidance_gain(split, metrics) if gain else None
        if g is not None:
            metrics["guidance_gain"] = g
        if by:
            metrics["by"] = self.evaluate_by(split, by)
        own, p = None, self.task.latent_prefix
        if self.task.blockwise and f"{p}fd_per_step" in result.curves:  # the evaluation just rolled the split out
            own = {**{k: result.metrics[f"{p}{k}"] for k in ("fd", "sl1", "cd")}, "fd_per_step": result.curves[f"{p}fd_per_step"]}
        d = self.action_diagnostics(split, own=own)
        if d is not None:
            metrics["actions"] = d
        return metrics, result

    def action_diagnostics(self, split: str = "test", start: str = "boundary", own: dict | None = None) -> dict | None:
        """The model's latent error beside persistence's and with permuted actions (an action-conditioned
        run; None otherwise): evaluation.action_diagnostics."""
        return action_diagnostics(self.model, self.data, split, self.device, self.config, start, own=own)

    # ---- predicting ------------------------------------------------------------------------
    def predictions(self, split: str = "test", indices=None) -> pa.Table:
        """One row per sample (sample_id, index and the task's columns): what `predict` writes."""
        return predictions(self.model, self.data, split, self.device, self.config, indices)

    def predict(self, split: str = "test", samples=None):
        """The predictions as a pandas DataFrame."""
        return self.predictions(split, samples).to_pandas()

    def rollout(self, split: str, horizons: list[int], start: str = "boundary") -> dict:
        """Recursive rollout at each horizon in dense frames (evaluation.rollout_eval)."""
        if self.model.vlm_head is not None:
            raise UserError("rollout needs a latent predictor; this run is the vlm-mlp baseline")
        result = rollout_eval(self.model, self.data, split, horizons, self.device, self.config, start)
        d = self.action_diagnostics(split, start)
        return {**result, "actions": d} if d is not None else result

    def batches(self, split: str = "train", batch_size: int | None = None, shuffle: bool = False):
        """The split as the trainer reads it: dicts of torch tensors on the run's device."""
        ds = self.data.dataset(split)
        loader, _ = make_loader(ds, self.config, shuffle=shuffle, batch_size=batch_size, device=self.device)
        for batch in loader:
            yield to_device(batch, self.device)

    # ---- drawing, acting, recording ---------------------------------------------------------
    def render(self, split: str, out: Path, samples: list[int] | None = None, worst: int | None = None,
               best: int | None = None, root=None, manifest=None, width: int = 480, fps: float | None = None,
               gif: bool = True, camera: str = "arkit", echo=print) -> list[dict]:
        """The chosen samples drawn on their own frames into `out` (render.py): mp4 (+ GIF) each, render.json."""
        return render_run(self, split, samples, worst, best, Path(out), root, manifest, width, fps, gif, camera, echo)

    def planner(self, low, high, solver: str = "cem", models: str | None = None, cost: str = COST, execute: int = 1,
                seed: int = 0, task: str = "", vlm_goal: bool = False, **solver_options) -> Planner:
        """A closed-loop planner over this rollout run (docs/planning.md): `act(frames, actions, goal_image)`
        takes the observations so far ([H, W, 3] uint8 each, the last the current one), the actions executed
        so far and the goal image, and returns the next `execute` actions [execute, A] within [low, high].
        vlm_goal: the VLM also sees the goal image (plan --vlm-goal). solver_options: horizon, samples, iterations, elites (SolverOptions)."""
        world = LatentWorld(self, models=models, cost=cost, vlm_goal=vlm_goal)
        low, high = np.asarray(low, np.float32).reshape(-1), np.asarray(high, np.float32).reshape(-1)
        if low.shape != (world.action_dim,) or high.shape != low.shape:
            raise UserError(f"action bounds of shape {low.shape}; the run's actions have {world.action_dim} values")
        world.task_text = task
        opts = SolverOptions(**solver_options)
        world.check_horizon(opts.horizon)
        return Planner(world, get_solver(solver, opts), low, high, execute=execute, seed=seed)

    def record(self, name: str, obj: dict) -> Path:
        """A result written into the run folder (strict JSON, atomically); its path."""
        write_json(self.path / name, obj)
        return self.path / name
