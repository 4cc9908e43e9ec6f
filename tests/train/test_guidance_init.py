"""Guidance at initialisation: an identity with a live gradient for every form, the release's gates, its
optimizer group, and old run configs (the end-to-end cue test is in test_guidance.py)."""

from __future__ import annotations

import pytest
import torch

from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.world.model import WorldModel

from trainutil import SMALL, batch_for, layout

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("init", ["zero", "tanh-gate"])
@pytest.mark.parametrize("cond", ["film", "xattn", "adaln"])
def test_guidance_is_an_identity_at_init(cond, init):
    lay = layout()
    m = WorldModel(TrainConfig(conditioning=cond, guidance_init=init, **SMALL), lay, "contact")
    plain = WorldModel(TrainConfig(conditioning="none", **SMALL), lay, "contact")
    plain.predictor.load_state_dict({k: v for k, v in m.predictor.state_dict().items() if k in plain.predictor.state_dict()})
    b = batch_for(lay)
    with torch.no_grad():
        assert torch.equal(m.predictor(b["past"], 2, m.guidance(b)), plain.predictor(b["past"], 2))


@pytest.mark.parametrize("cond", ["film", "xattn", "adaln"])
def test_default_guidance_gets_a_gradient_at_step_zero(cond):
    """The default (zero-initialised output layers): the layer that makes the guidance learns from step 0."""
    lay = layout()
    m = WorldModel(TrainConfig(conditioning=cond, **SMALL), lay, "contact")
    b = batch_for(lay)
    m(b)["future_hat"].square().mean().backward()
    grads = {n: p.grad for n, p in m.named_parameters() if p.grad is not None}
    if cond == "xattn":
        out_layers = [f"predictor.blocks.{i}.xattn.proj.weight" for i in range(2)]
    else:
        out_layers = [f"conditioner.mlps.{i}.3.weight" for i in range(2)]
    for name in out_layers:
        assert grads[name].abs().sum() > 0, name
    assert all(name in {n for n, _ in m.named_parameters()} for name in out_layers)


def test_release_gates_starve_the_film_mlp_at_step_zero():
    """The tanh-gate form: only the gate has a gradient at step 0; the MLP gets none until the gate opens."""
    lay = layout()
    m = WorldModel(TrainConfig(conditioning="film", guidance_init="tanh-gate", **SMALL), lay, "contact")
    m(batch_for(lay))["future_hat"].square().mean().backward()
    assert m.conditioner.gates.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in m.conditioner.mlps.parameters())


def test_guidance_lr_is_its_own_optimizer_group():
    from thinkjepa_train.training.fit import make_optimizer

    lay = layout()
    m = WorldModel(TrainConfig(conditioning="xattn", **SMALL), lay, "contact")
    opt = make_optimizer(m, TrainConfig(conditioning="xattn", guidance_lr=5e-3, **SMALL))
    lrs = [g["lr"] for g in opt.param_groups]
    assert lrs == [1e-4, 5e-3, 1e-3]
    guidance = {id(p) for p in opt.param_groups[1]["params"]}
    assert id(m.predictor.blocks[0].xattn.proj.weight) in guidance and id(m.conditioner.proj.weight) in guidance
    assert id(m.predictor.blocks[0].attn.qkv.weight) not in guidance
    assert sum(len(g["params"]) for g in opt.param_groups) == len(list(m.parameters()))


def test_runs_saved_before_guidance_init_existed_load_with_the_gates_they_were_trained_with():
    old = {k: v for k, v in TrainConfig().to_dict().items() if k not in ("guidance_init", "guidance_lr", "select")}
    assert TrainConfig.from_dict(old).guidance_init == "tanh-gate"
    assert TrainConfig.from_dict(TrainConfig().to_dict()).guidance_init == "zero"
