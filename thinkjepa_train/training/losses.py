"""Training loss: latent loss on future latents (MSE or L1) plus the task's loss, with configurable weights."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..config.settings import TrainConfig
from ..tasks import Task


def latent_loss(pred: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    pred, target = pred.float(), target.float()
    return F.mse_loss(pred, target) if kind == "mse" else F.l1_loss(pred, target)


def total_loss(out: dict, batch: dict, cfg: TrainConfig, task: Task, evaluating: bool = False
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted sum; returns the loss and its parts as floats for the log. In training, outputs that no
    parameter produced (a persistence copy) are left out; `evaluating` counts every output."""
    parts: dict[str, torch.Tensor] = {}
    if "future_hat" in out and (evaluating or out["future_hat"].requires_grad):
        parts["latent"] = cfg.latent_weight * latent_loss(out["future_hat"], batch["future"], cfg.latent_loss)
    if "future_rollout" in out:  # --rollout-weight: the recursive rollout's error (training only)
        parts["rollout"] = cfg.rollout_weight * latent_loss(out["future_rollout"], batch["future"], cfg.latent_loss)
    own = task.loss(out, batch, cfg, evaluating)
    if own is not None:
        parts["task"] = cfg.task_weight * own
    if not parts:
        return torch.zeros(()), {}
    loss = sum(parts.values())
    return loss, {k: float(v.detach()) for k, v in parts.items()}
