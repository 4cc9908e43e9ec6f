"""Proof of mechanism, fast form: a predictor trained on latents whose change is a known function of the
actions learns it (its error falls below persistence's), and feeding it other samples' actions raises its
error, so what it learned passes through its actions. In memory (the world model and the trainer's own
step and loss on tensors); tests/train/test_action_diagnostics.py shows the same through a store, fit and eval."""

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


@pytest.mark.parametrize("form", ["add", "token", "adaln"])
def test_a_predictor_learns_what_its_actions_do_and_other_actions_undo_it(form):
    """Each action form (--action-form) learns the actions' effect, and permuted actions undo it."""
    lay = layout(past_steps=2, future_steps=1, stored_future_steps=2, patches=4, dim=16, action_dim=3)
    ratio, permuted = learned(lay, False, 1.0, 0.0, form)  # the actions as drawn
    assert ratio < 0.5, ratio  # own error below half persistence's
    assert permuted > 1.5, permuted  # another sample's actions: 1.5x the own error


def test_the_rollout_loss_trains_through_the_models_own_blocks():
    """--rollout-weight: in training the recursive rollout (block 2 from predicted block 1) is an output with
    gradients and a part of the loss; it is the rollout evaluation computes; teacher forcing is unchanged."""
    from thinkjepa_train.training.losses import total_loss
    from trainutil import batch_for

    torch.manual_seed(0)
    lay = layout(past_steps=2, future_steps=2, stored_future_steps=4, action_dim=3)
    plain = TrainConfig(**SMALL, conditioning="none", task="rollout").validate()
    cfg = TrainConfig(**SMALL, conditioning="none", task="rollout", rollout_weight=0.5).validate()
    model = build_model(cfg, lay, "rollout", torch.device("cpu")).train()
    batch = batch_for(lay)
    out = model(batch)
    assert out["future_rollout"].requires_grad and out["future_rollout"].shape == batch["future"].shape
    loss, parts = total_loss(out, batch, cfg, model.task)
    assert set(parts) == {"latent", "rollout"}
    loss.backward()
    assert model.predictor.out_proj.weight.grad is not None
    model.eval()
    assert torch.allclose(model.rollout(batch, 2)["future_hat"], out["future_rollout"].detach(), atol=1e-5)
    assert "future_rollout" not in model(batch)  # evaluation: teacher forcing as without the option
    same = build_model(plain, lay, "rollout", torch.device("cpu")).train()
    assert "future_rollout" not in same(batch)
    with pytest.raises(Exception, match="--rollout-weight"):
        build_model(TrainConfig(**SMALL, rollout_weight=1.0).validate(), layout(), "contact", torch.device("cpu"))


def learned(lay, standardise: bool, scale: float, offset: float, form: str = "add") -> tuple[float, float]:
    """(error / persistence, permuted / own) after 40 steps on action_world with its actions recorded at
    another scale and offset (as an env's raw actions are, PushT's pixel targets in [0, 512])."""
    torch.manual_seed(0)
    cfg = TrainConfig(**{**SMALL, "dim": 32}, conditioning="none", predict_change=True, lr=3e-3, task="rollout",
                      standardise_actions=standardise, action_form=form).validate()
    model = build_model(cfg, lay, "rollout", torch.device("cpu"))
    opt = make_optimizer(model, cfg)
    train, test = action_world(256, lay, 0), action_world(64, lay, 1)
    for d in (train, test):
        d["actions"] = d["actions"] * scale + offset
    if standardise:
        model.predictor.set_action_stats(train["actions"].reshape(-1, lay.action_dim))
    for step in range(40):
        rows = torch.arange(step * 32, step * 32 + 32) % 256
        train_step(model, opt, {k: v[rows] for k, v in train.items()}, cfg, torch.device("cpu"))
    model.eval()
    own = latent_error(model, test)
    persistence = float((test["past"][:, -1:] - test["future"]).norm(dim=-1).mean())
    return own / persistence, latent_error(model, {**test, "actions": test["actions"].roll(1, 0)}) / own


def test_standardised_actions_learn_where_raw_scaled_ones_do_not():
    """--standardise-actions: the predictor sees (a - mean) / std with the train split's statistics, kept in
    its state dict (so in checkpoints, and a planner's candidates pass through them); on actions at PushT's
    scale it learns the dynamics that the same model fed the raw actions does not in as many steps."""
    lay = layout(past_steps=2, future_steps=1, stored_future_steps=2, patches=4, dim=16, action_dim=3)
    std_ratio, std_permuted = learned(lay, True, 100.0, 256.0)
    raw_ratio, _ = learned(lay, False, 100.0, 256.0)
    assert std_ratio < 0.3 and std_permuted > 3.0, (std_ratio, std_permuted)
    assert raw_ratio > 2 * std_ratio, (raw_ratio, std_ratio)
    cfg = TrainConfig(**SMALL, conditioning="none", task="rollout", standardise_actions=True).validate()
    model = build_model(cfg, lay, "rollout", torch.device("cpu"))
    model.predictor.set_action_stats(torch.tensor([[0.0, 1.0, 5.0], [2.0, 3.0, 5.0]]))
    state = model.state_dict()
    assert torch.equal(state["predictor.action_mean"], torch.tensor([1.0, 2.0, 5.0]))
    assert torch.equal(state["predictor.action_std"][2], torch.tensor(1.0))  # a constant dimension: std 1, not 0
    with pytest.raises(Exception, match="--standardise-actions"):  # no actions to standardise
        build_model(TrainConfig(**SMALL, standardise_actions=True).validate(), layout(), "contact", torch.device("cpu"))


def awake_model(lay, form: str, conditioning: str):
    """A rollout model in eval mode whose zero-initialised parameters (modulations, gates), which would hide a
    dependence, are drawn small instead."""
    torch.manual_seed(0)
    cfg = TrainConfig(**SMALL, conditioning=conditioning, task="rollout", action_form=form).validate()
    model = build_model(cfg, lay, "rollout", torch.device("cpu")).eval()
    with torch.no_grad():
        for prm in model.parameters():
            if not prm.abs().sum():
                prm.normal_(0, 0.1)
    return model


@pytest.mark.parametrize("form", ["token", "adaln"])
@pytest.mark.parametrize("conditioning", ["film", "adaln"])
def test_each_action_form_composes_with_the_guidance_and_keeps_the_shapes(form, conditioning):
    """An action form beside a guidance form (adaLN's per-token action modulation added to adaLN guidance's
    per-sample one): predictions of the data's shape, and they depend on the VLM features and the actions."""
    from trainutil import batch_for

    lay = layout(action_dim=3)
    model = awake_model(lay, form, conditioning)
    with torch.no_grad():
        batch = batch_for(lay)
        out = model(batch)["future_hat"]
        assert out.shape == batch["future"][:, :lay.future_steps].shape
        other = {k: (v.roll(1, 0) if k.startswith(("enc", "ar")) else v) for k, v in batch.items()}
        assert not torch.allclose(model(other)["future_hat"], out)  # the guidance reaches the predictions
        moved = {**batch, "actions": batch["actions"].roll(1, 0)}
        assert not torch.allclose(model(moved)["future_hat"], out)  # so do the actions
    with pytest.raises(Exception, match="--action-form"):
        build_model(TrainConfig(**SMALL, action_form=form).validate(), layout(), "contact", torch.device("cpu"))


@pytest.mark.parametrize("form,conditioning", [("add", "none"), ("token", "film"), ("adaln", "adaln"), ("add", "xattn")])
def test_a_shared_prefix_predicts_what_the_whole_context_predicts(form, conditioning):
    """The planner's candidates share their first context steps (observed latents, executed actions):
    computed once (WorldModel.shared_prefix) and attended to by the rest, the rollout is the one of the
    whole context, for every action form and guidance; per-sample steps after it still tell samples apart."""
    from trainutil import batch_for

    lay = layout(action_dim=3, past_steps=3, stored_future_steps=4, frames_per_step=1)
    model = awake_model(lay, form, conditioning)
    with torch.no_grad():
        one = batch_for(lay, b=1)
        many = {k: v.expand(5, *v.shape[1:]).clone() for k, v in one.items()}  # 5 samples, one context ...
        many["actions"][:, lay.past_steps - 1:] = torch.randn(5, *many["actions"][:, lay.past_steps - 1:].shape[1:])
        prefix = model.shared_prefix(one, lay.past_steps - 1)  # ... whose actions differ from step tp - 1 on
        assert prefix is not None and prefix.steps == lay.past_steps - 1
        whole = model.recursive(many, 2)["future_hat"]
        shared = model.recursive(many, 2, prefix)["future_hat"]
        assert torch.allclose(shared, whole, atol=1e-5), (shared - whole).abs().max()
        assert not torch.allclose(whole[0], whole[1])  # the candidates' own actions still count
    release = build_model(TrainConfig(**SMALL, conditioning="none", task="rollout", attention="full").validate(),
                          lay, "rollout", torch.device("cpu"))
    assert release.shared_prefix(one, 1) is None  # full attention: early steps see later ones, nothing to share
