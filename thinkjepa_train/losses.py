"""Training loss: latent loss on future latents (MSE or L1) plus the task loss, with configurable weights."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import TrainConfig


def latent_loss(pred: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    pred, target = pred.float(), target.float()
    return F.mse_loss(pred, target) if kind == "mse" else F.l1_loss(pred, target)


def trajectory_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """MSE over the valid (frame, joint) entries of [B, T, J, 3] trajectories."""
    w = valid.to(pred.dtype)[..., None]  # [B, T, J, 1]
    return ((pred.float() - target.float()) ** 2 * w).sum() / (w.sum() * 3).clamp(min=1.0)


def total_loss(out: dict, batch: dict, cfg: TrainConfig, task: str, evaluating: bool = False
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted sum; returns the loss and its parts as floats for the log. In training, outputs that no
    parameter produced (a persistence copy) are left out; `evaluating` counts every output."""
    parts: dict[str, torch.Tensor] = {}
    if "future_hat" in out and (evaluating or out["future_hat"].requires_grad):
        parts["latent"] = cfg.latent_weight * latent_loss(out["future_hat"], batch["future"], cfg.latent_loss)
    if task == "contact":
        parts["task"] = cfg.task_weight * F.binary_cross_entropy_with_logits(out["logit"].float(), batch["contact"].float())
    elif task == "trajectory" and (evaluating or out["traj"].requires_grad):
        parts["task"] = cfg.task_weight * trajectory_loss(out["traj"], batch["traj"], batch["traj_valid"])
    if not parts:
        return torch.zeros(()), {}
    loss = sum(parts.values())
    return loss, {k: float(v.detach()) for k, v in parts.items()}
