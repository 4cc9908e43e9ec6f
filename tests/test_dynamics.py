"""Proof of mechanism, fast form: a predictor trained on latents whose change is a known function of the
actions learns it (its error falls below persistence's), and feeding it other samples' actions raises its
error, so what it learned passes through its actions. In memory (the world model and the trainer's own
step and loss on tensors); tests/test_action_diagnostics.py shows the same through a store, fit and eval."""

from __future__ import annotations

import pytest
import torch

from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.training.fit import build_model, make_optimizer, train_step
from trainutil import SMALL, layout

pytestmark = pytest.mark.unit


def action_world(n: int, lay, seed: int) -> dict:
    """Windows whose every latent step is the previous one plus actions @ mix: the change is the actions'."""
    g = torch.Generator().manual_seed(seed)
    steps = lay.past_steps + lay.stored_future_steps
    mix = torch.randn(lay.action_dim, lay.dim, generator=torch.Generator().manual_seed(99)) / lay.action_dim ** 0.5
    actions = torch.randn(n, steps, lay.action_dim, generator=g)
    z = [torch.randn(n, lay.patches, lay.dim, generator=g)]
    for t in range(1, steps):
        z.append(z[-1] + (actions[:, t] @ mix)[:, None, :])
    z = torch.stack(z, 1)  # [n, steps, P, D]
    return {"past": z[:, :lay.past_steps], "future": z[:, lay.past_steps:], "actions": actions,
            "index": torch.arange(n)}


def latent_error(model, batch: dict) -> float:
    with torch.no_grad():
        return float((model.rollout(batch, 2)["future_hat"] - batch["future"]).norm(dim=-1).mean())


def test_a_predictor_learns_what_its_actions_do_and_other_actions_undo_it():
    torch.manual_seed(0)
    lay = layout(past_steps=2, future_steps=1, stored_future_steps=2, patches=4, dim=16, action_dim=3)
    cfg = TrainConfig(**{**SMALL, "dim": 32}, conditioning="none", predict_change=True, lr=3e-3, task="rollout").validate()
    model = build_model(cfg, lay, "rollout", torch.device("cpu"))
    opt = make_optimizer(model, cfg)
    train, test = action_world(256, lay, 0), action_world(64, lay, 1)
    for step in range(40):
        rows = torch.arange(step * 32, step * 32 + 32) % 256
        train_step(model, opt, {k: v[rows] for k, v in train.items()}, cfg, torch.device("cpu"))
    model.eval()
    own = latent_error(model, test)
    persistence = float((test["past"][:, -1:] - test["future"]).norm(dim=-1).mean())
    permuted = latent_error(model, {**test, "actions": test["actions"].roll(1, 0)})
    assert own < 0.5 * persistence, (own, persistence)
    assert permuted > 1.5 * own, (permuted, own)
