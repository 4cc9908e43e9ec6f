"""What a task is: everything task specific about reading, modelling, scoring and reporting, in one object.

The data path, the world model, the loss, the loop, predict, eval, tabulate and grids ask the task
(`thinkjepa_train.tasks.get_task(name)`); none of them knows a task by name. A new task is one
subclass registered with `tasks.register`: docs/tasks.md walks through one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from thinkjepa_cache.infra.errors import UserError

from ..viz.drawing import plain_frames

if TYPE_CHECKING:
    from thinkjepa_cache.store import Store, StoreHeader

    from ..config.settings import TrainConfig
    from ..data.samples import SampleDataset
    from ..viz.drawing import RenderSample
    from ..config.layout import Layout
    from ..world.model import WorldModel


@dataclass(frozen=True)
class Window:
    """The dense frames of one item's window: [lo, boundary) observed, [boundary, hi) to predict."""

    lo: int
    boundary: int
    hi: int
    past_steps: int
    future_steps: int


class Accumulator:
    """A task's metrics over evaluation batches in bounded memory: `add(batch, out)` per batch, then
    `result()`; `arrays()` are the per-sample outputs kept for predict and plots (each [N, ...])."""

    def __init__(self, keep: bool):
        self.keep = keep
        self.kept: dict[str, list[np.ndarray]] = {}

    def hold(self, **columns: torch.Tensor) -> None:
        for k, v in columns.items():
            self.kept.setdefault(k, []).append(v.detach().float().cpu().numpy() if v.is_floating_point() else v.cpu().numpy())

    def add(self, batch: dict, out: dict) -> None:
        pass

    def result(self) -> dict[str, float]:
        return {}

    def curves(self) -> dict[str, list]:
        """Per-frame or per-step curves of the task's metric (e.g. ADE per future frame), for eval's JSON."""
        return {}

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.concatenate(v) for k, v in self.kept.items()}


class Task:
    """Base task: no target, no head, no task loss or metrics (the latent predictor's own loss and
    latent distances are the loop's). Subclasses set the class attributes and override what they own."""

    name: str = ""
    help: str = ""
    selection: tuple[str, bool] = ("loss", False)  # the metric that picks `best`, and whether higher is better
    columns: tuple[str, ...] = ()  # `tabulate` columns
    metric_names: tuple[str, ...] = ()  # what its evaluation reports beyond latent_* and loss (grid files check it)
    horizon_metric_names: tuple[str, ...] = ()  # what `rollout` reports per horizon beyond latent_*
    lower_is_better: tuple[str, ...] = ()  # which of those are errors (tables, grids and plots mark the best)
    latent_prefix: str = "latent_"  # latent distances are reported as latent_fd, ... ('' : they are the task metrics)
    blockwise: bool = False  # trained teacher-forced block by block; evaluated by rollout over every stored step
    finite_arrays: tuple[str, ...] = ()  # target arrays the model reads as inputs: checked finite when read

    # ---- the store -------------------------------------------------------------------------
    def arrays(self, cfg: "TrainConfig") -> list[str]:
        """Target arrays read per sample, a shard at a time."""
        return []

    def small_arrays(self, cfg: "TrainConfig") -> list[str]:
        """Target arrays small enough to load whole once (e.g. one label per sample)."""
        return []

    def explain_missing(self, store: "Store", cfg: "TrainConfig", missing: list[str]) -> str | None:
        """A better message than 'needs arrays ...' for what a store lacks, or None."""
        return None

    def load(self, store: "Store", cfg: "TrainConfig") -> dict[str, Any]:
        """What items read besides the lazily read arrays: the small arrays, loaded once, and flags."""
        return {name: np.asarray(store.read(name, slice(None))) for name in self.small_arrays(cfg)}

    def future_steps(self, cfg: "TrainConfig", past: int, stored: int) -> int:
        """Predicted steps per block when --future-steps is 0."""
        return stored

    def check_future_steps(self, steps: int, stored: int) -> None:
        """Refuse a block length this task cannot use (a UserError)."""

    def layout_fields(self, header: "StoreHeader") -> dict[str, int]:
        """Task-specific Layout fields from the store's header: action_dim (rollout), or task_dims, any
        sizes a task's own head needs (e.g. `header.dims.targets[name].shape`)."""
        return {}

    def item(self, ds: "SampleDataset", i: int, w: Window) -> dict[str, torch.Tensor]:
        """Sample i's task fields for one window."""
        return {}

    # ---- the model -------------------------------------------------------------------------
    def check_config(self, cfg: "TrainConfig") -> None:
        """Refuse options this task's head does not have (a UserError): by default the trajectory head's
        --head, --head-input and --head-detach."""
        if (cfg.head, cfg.head_input, cfg.head_detach) != ("ours", "all", False):
            raise UserError(f"--head, --head-input and --head-detach choose the trajectory head; the {self.name} task "
                            "has its own (leave them at ours / all / false)")

    def needs_predictor(self, cfg: "TrainConfig") -> bool:
        return True

    def head(self, cfg: "TrainConfig", layout: "Layout", predicts: bool) -> nn.Module | None:
        """The head over the latents (observed, then predicted when `predicts`), or None."""
        return None

    def vlm_head_shape(self, layout: "Layout") -> tuple[int, ...]:
        """Output shape per sample of the vlm-mlp baseline's head."""
        raise UserError(f"--model vlm-mlp has no output for the {self.name} task; use --model vlm-only")

    def vlm_outputs(self, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """The vlm-mlp head's output [B, *vlm_head_shape] as named outputs."""
        return {}

    def outputs(self, model: "WorldModel", batch: dict, past: torch.Tensor, future_hat: torch.Tensor | None
                ) -> dict[str, torch.Tensor]:
        """Task outputs of one window from the observed latents [B, tp, P, D] and the predicted ones."""
        return {}

    def block_outputs(self, model: "WorldModel", batch: dict, ctx: torch.Tensor, block: torch.Tensor
                      ) -> dict[str, torch.Tensor]:
        """Task outputs of one rollout block (its context and prediction), concatenated over blocks on dim 1."""
        return {}

    # ---- scoring ---------------------------------------------------------------------------
    def loss(self, out: dict, batch: dict, cfg: "TrainConfig", evaluating: bool) -> torch.Tensor | None:
        """The unweighted task loss, or None (nothing to train: e.g. a persistence copy)."""
        return None

    def metrics(self, keep: bool) -> Accumulator:
        """The evaluation accumulator; with keep, it also keeps the per-sample outputs."""
        return Accumulator(keep)

    def horizon_metrics(self, horizons: list[int]):
        """`rollout`'s task metrics at each horizon (in frames): an object with add(batch, out) per
        batch and result(h) per horizon (and optionally curves(), per rolled-out frame), or None."""
        return None

    def sample_errors(self, arrays: dict[str, np.ndarray]) -> tuple[str, np.ndarray]:
        """(name, one error per sample, higher is worse) from evaluate's kept arrays: what `render --worst`
        and `--best` rank by. By default the sample's latent FD."""
        if "latent_fd" not in arrays:
            raise UserError(f"the {self.name} task has no per-sample error to rank by; pass --samples")
        return "latent_fd", arrays["latent_fd"]

    def selection_value(self, metrics: dict) -> tuple[float, float]:
        """(task metric, -loss), higher is better: a tie on the metric (common on a small val split)
        goes to the lower val loss. An undefined metric (AUC of a one-class split) falls back to acc."""
        key, higher = self.selection
        v = metrics.get(key, float("nan"))
        if isinstance(v, float) and v != v:
            v = metrics.get("acc", 0.0)
        return (v if higher else -v), -metrics.get("loss", 0.0)

    # ---- reporting -------------------------------------------------------------------------
    def prediction_columns(self, arrays: dict[str, np.ndarray]) -> tuple[dict[str, list], dict[bytes, bytes]]:
        """(`predict`'s Parquet columns beyond sample_id and index, schema metadata)."""
        return {}, {}

    def plots(self, run: Path, split: str, arrays: dict[str, np.ndarray], metrics: dict) -> None:
        """`eval`'s figures in the run folder."""

    def render_arrays(self, store: "Store", cfg: "TrainConfig") -> list[str]:
        """Per-sample store arrays `render` needs beyond the item (e.g. the intrinsics); a UserError
        when the store or the run cannot be drawn."""
        return []

    def render(self, sample: "RenderSample", width: int) -> list[np.ndarray]:
        """`render`'s frames [H, W, 3] uint8 of one sample (thinkjepa_train.viz.drawing has the helpers): by
        default each frame with its role and the latent FD of its step."""
        return plain_frames(sample, width)

    def __repr__(self) -> str:
        return f"<task {self.name}>"
