"""Stage two: data over a store, predictor and guidance shapes, causality, per-sample guidance, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from thinkjepa_cache.infra.errors import UserError
from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.data.samples import ShardShuffleSampler, StoreData
from thinkjepa_train.data.synthetic import THINK_IDS, write_synthetic_store
from thinkjepa_train.models.guidance import pyramid_level
from thinkjepa_train.models.predictor import Predictor, frame_causal_mask
from thinkjepa_train.training.evaluate import evaluate
from thinkjepa_train.training.fit import fit
from thinkjepa_train.world.model import WorldModel, check_registered

from trainutil import QUIET, SMALL, batch_for, layout, opened

pytestmark = pytest.mark.integration

@pytest.mark.parametrize("conditioning", ["film", "xattn", "adaln", "none"])
@pytest.mark.parametrize("sources", [["enc"], ["ar"], ["enc", "ar"]])
@pytest.mark.parametrize("levels", [1, 3])
def test_shapes_for_every_conditioning_source_and_layer_selection(conditioning, sources, levels):
    lay = layout(vlm_layers=(0, 4, 8)[:levels])
    cfg = TrainConfig(conditioning=conditioning, sources=sources, **SMALL)
    batch = batch_for(lay)
    batch = {k: (v[:, :levels] if k.endswith(("_mean", "_tok")) else v) for k, v in batch.items()}
    for task in ("contact", "trajectory"):
        out = WorldModel(cfg, lay, task)(batch)
        assert out["future_hat"].shape == (3, 2, 4, 32)  # [B, tf, P, D]
        if task == "contact":
            assert out["logit"].shape == (3,)
        else:
            assert out["traj"].shape == (3, 4, 4, 3)  # [B, tf frames, J, 3]
        assert torch.isfinite(out["future_hat"]).all()


def test_baselines_and_observed_only_head_shapes():
    lay = layout()
    batch = batch_for(lay)
    out = WorldModel(TrainConfig(model="vlm-mlp", **SMALL), lay, "trajectory")(batch)
    assert out["traj"].shape == (3, 4, 4, 3) and "future_hat" not in out
    out = WorldModel(TrainConfig(model="persistence", **SMALL), lay, "trajectory")(batch)
    assert torch.equal(out["traj"], batch["traj_past"][:, -1:].expand(-1, 4, -1, -1))
    assert torch.equal(out["future_hat"], batch["past"][:, -1:].expand(-1, 2, -1, -1))
    m = WorldModel(TrainConfig(contact_head="observed", **SMALL), lay, "contact")
    assert m.predictor is None and m(batch)["logit"].shape == (3,)


def test_pyramid_mapping_conditions_every_block():
    assert [pyramid_level(i, 12, 8) for i in range(12)] == [0, 1, 1, 2, 3, 3, 4, 4, 5, 6, 6, 7]
    assert [pyramid_level(i, 12, 1) for i in range(12)] == [0] * 12  # one layer: every block, not only the first
    lay = layout(vlm_layers=(8,))
    m = WorldModel(TrainConfig(conditioning="film", **SMALL), lay, "contact")
    open_guidance(m)
    b = batch_for(lay)
    b = {k: (v[:, :1] if k.endswith("_mean") else v) for k, v in b.items()}
    g = m.conditioner(b)
    assert all(g.for_block(i)["film"][0].abs().sum() > 0 for i in range(2))


def open_guidance(m: WorldModel) -> None:
    """Give every zero-initialised guidance output layer random weights and open every gate."""
    with torch.no_grad():
        for name, prm in m.named_parameters():
            if "gates" in name:
                prm.fill_(1.0)
            elif prm.dim() == 2 and not prm.abs().sum() and ("conditioner.mlps" in name or "xattn.proj" in name):
                torch.nn.init.normal_(prm, std=0.1)


@pytest.mark.parametrize("form", ["add", "token", "adaln"])
def test_causality_prediction_at_step_t_ignores_later_steps(form):
    """The prediction for step t is a function of steps <= t: later actions (the only inputs after the
    context) change only the predictions from their own step on, whichever way actions enter."""
    torch.manual_seed(0)
    p = Predictor(in_dim=16, dim=32, depth=2, heads=2, grid=(2, 2), action_dim=3, action_form=form).eval()
    with torch.no_grad():
        for prm in p.action_form.parameters():  # adaLN-Zero starts ignoring the actions: give it some weights
            prm.normal_(0, 0.1)
    past = torch.randn(2, 2, 4, 16)  # 2 context steps, then 4 predicted ones (absolute steps 2-5)
    actions = torch.randn(2, 6, 3)
    with torch.no_grad():
        ref = p(past, 4, actions=actions)  # [B, 4, P, D]
        for t in range(2, 5):
            acts = actions.clone()
            acts[:, t + 1:] = torch.randn_like(acts[:, t + 1:])  # actions after step t change
            out = p(past, 4, actions=acts)
            assert torch.allclose(out[:, :t - 1], ref[:, :t - 1], atol=1e-5), f"step <= {t} saw a later step"
            assert not torch.allclose(out[:, t - 1:], ref[:, t - 1:])
    mask = frame_causal_mask(3, 2)
    assert mask.tolist()[2] == [True, True, True, True, False, False]  # token 2 is at step 1: sees steps 0-1


@pytest.mark.parametrize("grid, tp, tf, b, cond", [((2, 2), 2, 2, 3, "film"), ((3, 3), 3, 1, 2, "xattn"),
                                                     ((1, 5), 1, 4, 1, "adaln"), ((2, 3), 4, 2, 2, "none")])
def test_causal_attention_by_key_prefixes_equals_the_masked_reference(grid, tp, tf, b, cond):
    """The default causal attention skips the blocks the frame-causal mask hides: the same outputs and
    gradients (of every parameter and the input) as SDPA with the dense mask, at odd patch counts,
    batch > 1, every guidance form, and over the rollout's contexts (1, 2, ... tp steps)."""
    from thinkjepa_train.models.predictor import frame_causal_attention

    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 3, 4 * 5, 8, dtype=torch.float64) for _ in range(3))
    ref = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=frame_causal_mask(4, 5))
    assert torch.allclose(frame_causal_attention(q, k, v, 5), ref, atol=1e-12)
    lay = layout(past_steps=tp, future_steps=tf, stored_future_steps=tf, patches=grid[0] * grid[1], grid=grid)
    fast = WorldModel(TrainConfig(conditioning=cond, **SMALL), lay, "contact")
    slow = WorldModel(TrainConfig(conditioning=cond, attention="causal-mask", **SMALL), lay, "contact")
    open_guidance(fast)
    slow.load_state_dict(fast.state_dict())
    batch = batch_for(lay, b=b)
    for ctx in range(1, tp + 1):  # a rollout feeds contexts of every length up to tp
        past = batch["past"][:, :ctx].clone().requires_grad_(True)
        past2 = past.detach().clone().requires_grad_(True)
        g = torch.Generator().manual_seed(ctx)
        out, out2 = fast.predictor(past, tf, fast.guidance(batch)), slow.predictor(past2, tf, slow.guidance(batch))
        def close(a, b):  # float32 summation order: equal to 1e-5 of the tensor's scale
            return bool((a - b).abs().max() <= 1e-5 * b.abs().max() + 1e-6)

        assert close(out, out2), (ctx, (out - out2).abs().max())
        w = torch.randn(out.shape, generator=g)
        (out * w).sum().backward()
        (out2 * w).sum().backward()
        assert close(past.grad, past2.grad), ctx
        for (name, p1), p2 in zip(fast.named_parameters(), slow.parameters()):
            if p1.grad is not None:
                assert close(p1.grad, p2.grad), (ctx, name)
        fast.zero_grad(), slow.zero_grad()


def test_guidance_is_per_sample_not_batch_averaged():
    """Each sample's prediction depends on its own VLM features only."""
    lay = layout()
    for cond in ("film", "xattn", "adaln"):
        m = WorldModel(TrainConfig(conditioning=cond, **SMALL), lay, "contact").eval()
        open_guidance(m)
        b = batch_for(lay)
        b2 = {k: v.clone() for k, v in b.items()}
        for k in ("enc_mean", "ar_mean", "enc_tok", "ar_tok"):
            b2[k][1] += 3.0  # change sample 1's VLM features only
        with torch.no_grad():
            y1, y2 = m(b)["future_hat"], m(b2)["future_hat"]
        assert torch.allclose(y1[[0, 2]], y2[[0, 2]], atol=1e-5), cond
        assert not torch.allclose(y1[1], y2[1]), cond


def test_film_beats_none_and_permuted_vlm_features_remove_the_gain(syn, tmp_path):
    """The label lives in the VLM features only: film must learn it, none cannot, permuting them kills it."""
    permuted = write_synthetic_store(tmp_path / "permuted.zarr", permute_vlm=True)
    acc = {}
    for cond in ("film", "none"):
        cfg = TrainConfig(store=str(syn), conditioning=cond, epochs=12, lr=1e-3, **SMALL)
        fit(cfg, tmp_path / cond, **QUIET)
        model, data, c = opened(tmp_path / cond, "last")
        acc[cond] = evaluate(model, data, "all", torch.device("cpu"), c).metrics["acc"]
        if cond == "film":
            model, data, c = opened(tmp_path / cond, "last", str(permuted))
            acc["film-permuted"] = evaluate(model, data, "all", torch.device("cpu"), c).metrics["acc"]
    assert acc["film"] > 0.85, acc
    assert acc["none"] < 0.7, acc
    assert acc["film-permuted"] < 0.7, acc


def test_resume_ends_with_the_same_weights(syn, tmp_path):
    cfg = TrainConfig(store=str(syn), epochs=2, checkpoint_every=3, **SMALL)
    fit(cfg, tmp_path / "clean", **QUIET)
    # an interrupted run: stops after step 4 without saving; its last checkpoint is from step 3
    cut = fit(cfg, tmp_path / "cut", stop_after=4, **QUIET)
    assert not cut.finished and cut.steps == 4
    assert json.loads((tmp_path / "cut" / "last.json").read_text())["step"] == 3
    fit(cfg, tmp_path / "cut", resume=True, **QUIET)
    from safetensors.torch import load_file

    a, b = load_file(tmp_path / "clean" / "last.safetensors"), load_file(tmp_path / "cut" / "last.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        if k.startswith(("model.", "optim.")):
            assert torch.equal(a[k], b[k]), k


def test_fit_out_run_resume_alone_continues_from_the_runs_own_config(syn, tmp_path, capsys):
    """`fit --out RUN --resume` with no other flag (not even --store): the run's config.json, then the same
    weights as an uninterrupted run; a flag that would change the run, or a run whose last checkpoint is
    gone, is one line and leaves the folder as it was (no tracker started)."""
    from safetensors.torch import load_file

    from conftest import run_main
    from thinkjepa_train.cli import main as train_main

    cfg = TrainConfig(store=str(syn), epochs=2, checkpoint_every=3, batch_size=4, **SMALL)  # not the default batch
    fit(cfg, tmp_path / "clean", **QUIET)
    fit(cfg, tmp_path / "cut", stop_after=4, **QUIET)
    cut = tmp_path / "cut"
    before = sorted(p.name for p in cut.iterdir())
    code, _, err = run_main(train_main, ["fit", "--out", cut, "--resume", "--lr", "5e-4", "--tracker", "tensorboard",
                                         "--no-progress"], capsys)
    assert code == 2 and "lr: run has 0.0001, now 0.0005" in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in cut.iterdir()) == before  # no tracker folder, nothing written
    code, _, err = run_main(train_main, ["fit", "--out", cut, "--resume", "--no-progress"], capsys)
    assert code == 0, err
    a, b = load_file(tmp_path / "clean" / "last.safetensors"), load_file(cut / "last.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a if k.startswith(("model.", "optim.")))
    for name in ("last.json", "last.safetensors", "best.json", "best.safetensors"):
        (cut / name).unlink()
    code, _, err = run_main(train_main, ["fit", "--out", cut, "--resume", "--no-progress"], capsys)
    assert code == 2 and "nothing to resume from" in err and len(err.strip().splitlines()) == 1, err


def test_resume_refuses_a_changed_config_and_a_rerun_without_resume(syn, tmp_path):
    cfg = TrainConfig(store=str(syn), epochs=1, **SMALL)
    fit(cfg, tmp_path / "r", **QUIET)
    with pytest.raises(UserError, match="--resume"):
        fit(cfg, tmp_path / "r", **QUIET)
    with pytest.raises(UserError, match="lr"):
        fit(TrainConfig(store=str(syn), epochs=2, **{**SMALL, "log_every": 1000}, lr=5e-4), tmp_path / "r", resume=True, **QUIET)


def test_vlm_token_means_mask_padding_and_dropped_tokens(syn):
    from thinkjepa_cache.store import Store

    data = StoreData(TrainConfig(store=str(syn), drop_tokens="think", layers="0,8"))
    assert data.drop == THINK_IDS and data.layout.vlm_layers == (0, 8)
    ds = data.dataset("train")
    item = ds[3]
    i = int(ds.indices[3])
    st = Store.open(syn)
    ar = st.read("vlm/ar", i)[[0, 2]]  # [2, A, Dc]
    ids, n = st.read("vlm/ar_ids", i), int(st.read("vlm/ar_len", i))
    keep = (np.arange(len(ids)) < n) & ~np.isin(ids, THINK_IDS)
    assert not keep[0]  # the </think> marker is left out
    np.testing.assert_allclose(item["ar_mean"].numpy(), ar[:, keep].mean(1), rtol=1e-6)


def test_layer_selection():
    from thinkjepa_train.data.samples import select_layers

    stored = [0, 4, 8, 12, 16, 20, 24, 27]
    assert select_layers("all", stored) == list(range(8))
    assert select_layers("last", stored) == [7]
    assert select_layers("mid", stored) == [4]
    assert select_layers("0,27", stored) == [0, 7]
    with pytest.raises(UserError, match="not in the store"):
        select_layers("5", stored)


def test_shard_sampler_is_seeded_shard_local_and_splits_ranks():
    shards = np.repeat(np.arange(4), 8)  # 32 positions in 4 shards
    s = ShardShuffleSampler(shards, seed=1)
    s.set_epoch(0)
    order = s.order()
    assert sorted(order.tolist()) == list(range(32))
    assert all(len(set(shards[order[k:k + 8]])) == 1 for k in range(0, 32, 8))  # one shard at a time
    s.set_epoch(1)
    assert not np.array_equal(s.order(), order)
    s.set_epoch(0, start=5)
    assert list(s) == order[5:].tolist()
    ranks = [ShardShuffleSampler(shards, seed=1, rank=r, world=2) for r in range(2)]
    parts = [r.order() for r in ranks]
    assert len(parts[0]) == len(parts[1]) == 16 and not set(parts[0]) & set(parts[1])


def test_store_checks_name_what_is_missing(syn, tmp_path):
    bad = tmp_path / "nope.zarr"
    with pytest.raises(UserError, match="not a thinkjepa store"):
        StoreData(TrainConfig(store=str(bad)))
    with pytest.raises(UserError, match="--task"):
        check_registered(TrainConfig(task="segmentation").validate())
    with pytest.raises(UserError, match="holds 2 past"):
        StoreData(TrainConfig(store=str(syn), past_steps=3))


def test_a_run_refuses_a_store_of_another_layout_opened_or_swapped_in(syn, tmp_path):
    from thinkjepa_train.run.trained import Run

    fit(TrainConfig(store=str(syn), epochs=1, **SMALL), tmp_path / "r", **QUIET)
    wider = write_synthetic_store(tmp_path / "wider.zarr", grid=3)  # 9 patches a step, not 4
    with pytest.raises(UserError, match="wider.zarr: its layout differs from the one .* was trained on"):
        Run.open(tmp_path / "r", store=str(wider))
    run = Run.open(tmp_path / "r")
    with pytest.raises(UserError, match="wider.zarr: its layout differs from the one .* was trained on"):
        run.on_store(str(wider))
    assert run.on_store(str(syn)).model is run.model  # the same layout: the same model, not read again


def test_trajectory_and_rollout_tasks_train_and_roll_out(syn, tmp_path):
    from thinkjepa_train.training.evaluate import rollout_eval

    m = fit(TrainConfig(store=str(syn), task="trajectory", epochs=1, **SMALL), tmp_path / "traj", **QUIET).metrics
    assert {"ade", "fde", "acc", "latent_fd"} <= set(m)
    m = fit(TrainConfig(store=str(syn), task="rollout", past_steps=1, epochs=20, lr=3e-3, **SMALL), tmp_path / "roll", **QUIET).metrics
    assert {"fd", "sl1", "cd"} <= set(m)
    model, data, cfg = opened(tmp_path / "roll", "best")
    assert data.layout.future_steps == 1 and data.layout.action_dim == 8  # 2 frames x 4 per step
    res = rollout_eval(model, data, "test", [2, 4, 8], torch.device("cpu"), cfg)
    assert set(res["horizons"]["4"]) == {"latent_fd", "latent_sl1", "latent_cd"}
    assert "skipped" in res["horizons"]["8"]  # the store holds 4 future frames
    p = fit(TrainConfig(store=str(syn), task="rollout", model="persistence", past_steps=1, epochs=1, **SMALL),
            tmp_path / "persist", **QUIET).metrics
    assert p["fd"] > m["fd"]  # the learned action-conditioned rollout beats copy-last


def test_resume_of_a_finished_run_reports_it_and_resume_starts_a_new_one(syn, tmp_path):
    cfg = TrainConfig(store=str(syn), epochs=1, **SMALL)
    first = fit(cfg, tmp_path / "r", resume=True, **QUIET)  # nothing to resume: starts the run
    again = fit(cfg, tmp_path / "r", resume=True, **QUIET)  # finished: no step, same metrics
    assert json.loads((tmp_path / "r" / "last.json").read_text())["step"] == 5
    assert first.finished and again.finished and (first.steps, again.steps) == (5, 5)
    assert again.metrics == first.metrics
