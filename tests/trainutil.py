"""What stage-two tests share: quiet, small run settings, a Layout and a random batch for it."""

from __future__ import annotations

import torch

from thinkjepa_train.config.layout import Layout

QUIET = dict(progress=False, echo=lambda *a: None)
SMALL = dict(dim=32, depth=2, heads=2, log_every=1000)


def two_row_grid(title: str, epochs: int, grid_extra: str = "") -> str:
    """A grid file's text: rows film and none, one seed, small predictors, the test split's acc and AUC."""
    return f"""
[grid]
title = "{title}"
seeds = [0]
split = "test"
metrics = ["acc", "auc"]
{grid_extra}
[base]
epochs = {epochs}
dim = 32
depth = 1
heads = 2
batch_size = 8

[rows.film]
label = "FiLM"

[rows.none]
label = "none"
conditioning = "none"
"""


def layout(**kw) -> Layout:
    base = dict(past_steps=2, future_steps=2, stored_future_steps=2, patches=4, grid=(2, 2), dim=32, frames_per_step=2,
                vlm_layers=(0, 4, 8), vlm_dim=16, enc_tokens=12, ar_tokens=6, joints=4, action_dim=0)
    return Layout(**{**base, **kw})


def batch_for(lay: Layout, b: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    L = len(lay.vlm_layers)
    out = {"past": torch.randn(b, lay.past_steps, lay.patches, lay.dim, generator=g),
           "future": torch.randn(b, lay.stored_future_steps, lay.patches, lay.dim, generator=g),
           "contact": torch.tensor([0.0, 1.0, 1.0][:b]),
           "traj": torch.randn(b, lay.future_steps * 2, lay.joints, 3, generator=g),
           "traj_past": torch.randn(b, lay.past_steps * 2, lay.joints, 3, generator=g),
           "traj_valid": torch.ones(b, lay.future_steps * 2, lay.joints, dtype=torch.bool)}
    for s, n in (("enc", lay.enc_tokens), ("ar", lay.ar_tokens)):
        out[f"{s}_mean"] = torch.randn(b, L, lay.vlm_dim, generator=g)
        out[f"{s}_tok"] = torch.randn(b, L, n, lay.vlm_dim, generator=g)
        out[f"{s}_mask"] = torch.rand(b, n, generator=g) > 0.3
    if lay.action_dim:
        out["actions"] = torch.randn(b, lay.past_steps + lay.stored_future_steps, lay.action_dim, generator=g)
    return out


def opened(run, which=None, store=None):
    """(model, data, config) of a run folder opened on the CPU (thinkjepa_train.run.trained.Run.open)."""
    from thinkjepa_train.run.trained import Run

    r = Run.open(run, which, store, "cpu")
    return r.model, r.data, r.config
