"""What stage-two tests share: quiet, small run settings, a Layout and a random batch for it, a release
checkpoint written from the documented keys."""

from __future__ import annotations

import collections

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


def release_checkpoint(W: int, D: int, Dc: int, depth: int, joints: int, hidden: int, legacy: bool = False,
                       seed: int = 0) -> dict:
    """Every key of a release ckpt_*.pt at these sizes (REFERENCE 4b), random tensors."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.randn(*shape, generator=g) * 0.1

    pred = {"guidance_layer_scale": r(depth, 1, 1), "context_adapter.weight": r(W, D), "context_adapter.bias": r(W),
            "query_templates.0": r(1, 1, W), "query_templates.1": r(1, 1, W), "rollout_norm.weight": 1 + r(W),
            "rollout_norm.bias": r(W), "output_adapter.weight": r(D, W), "output_adapter.bias": r(D),
            "guidance_old_adapter.weight": r(W, Dc), "guidance_new_adapter.weight": r(W, Dc)}
    for i in range(depth):
        b = f"{'predictor_blocks' if legacy else 'rollout_layers'}.{i}."
        pred.update({b + "norm1.weight": 1 + r(W), b + "norm1.bias": r(W), b + "norm2.weight": 1 + r(W), b + "norm2.bias": r(W),
                     b + "attn.qkv.weight": r(3 * W, W), b + "attn.qkv.bias": r(3 * W), b + "attn.proj.weight": r(W, W),
                     b + "attn.proj.bias": r(W), b + "mlp.fc1.weight": r(4 * W, W), b + "mlp.fc1.bias": r(4 * W),
                     b + "mlp.fc2.weight": r(W, 4 * W), b + "mlp.fc2.bias": r(W)})
        f = f"guidance_fusion_mlps.{i}."
        pred.update({f + "0.weight": 1 + r(4 * W), f + "0.bias": r(4 * W), f + "1.weight": r(hidden, 4 * W), f + "1.bias": r(hidden),
                     f + "3.weight": r(2 * W, hidden), f + "3.bias": r(2 * W)})
    cls = {"token_query": r(1, 1, D), "token_attn.in_proj_weight": r(3 * D, D), "token_attn.in_proj_bias": r(3 * D),
           "token_attn.out_proj.weight": r(D, D), "token_attn.out_proj.bias": r(D), "ln_in.weight": 1 + r(D),
           "ln_in.bias": r(D), "mlp_in.0.weight": r(D, D), "mlp_in.0.bias": r(D), "temporal_mlp.0.weight": r(D, D),
           "temporal_mlp.0.bias": r(D), "temporal_mlp.3.weight": r(D, D), "temporal_mlp.3.bias": r(D),
           "ln_out.weight": 1 + r(D), "ln_out.bias": r(D), "fc_out.weight": r(joints * 3, D), "fc_out.bias": r(joints * 3)}
    scheduler = {"milestones": collections.Counter({66: 1, 133: 1}), "gamma": 0.1, "last_epoch": 12}
    return {"epoch": 11, "cls_model": cls, "optimizer": {"state": {}, "param_groups": [{"lr": 1e-3, "params": [0]}]},
            "best": {"epoch": 9, "ade": 0.07}, "predictor": pred, "optimizer_pred": {"state": {}, "param_groups": []},
            "scheduler": scheduler, "scaler": {}, "args": dict(RELEASE_ARGS), "target_epochs": 200}


# vars(args) of the release's parser for its README's training command with --trajmode traj, at the
# synthetic store's 4 + 4 frames (tests/train/test_release_args.py checks each argument's effect)
RELEASE_ARGS = {"epochs": 200, "predictor": "thinkjepa", "backbone": "vjepa", "optimize_together_downstream": True,
                "seed": 42, "train_batch_size": 16, "past_T": 4, "future_T": 4, "temporal_stride": 1, "trajmode": "traj",
                "thinkjepa_vlm_source": "both", "thinkjepa_vlm_layer_selector": "last", "thinkjepa_vlm_cond_mode": "film",
                "lr": 1e-3, "lr_pred": 1e-4, "use_npz_cache": True, "skip_vjepa": True, "thinkjepa_vlm_old_dim": 0,
                "joint_pred": False}
