"""Paper and release fidelity of stage two: prefill truncation as a flag, the release's attention."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.data.samples import StoreData
from thinkjepa_train.data.synthetic import write_synthetic_store
from thinkjepa_train.models.predictor import Predictor

pytestmark = pytest.mark.integration


def test_enc_tokens_uses_only_the_first_n_prefill_tokens(syn):
    from thinkjepa_cache.store import Store

    st = Store.open(syn)
    full = StoreData(TrainConfig(store=str(syn))).dataset("train")
    cut = StoreData(TrainConfig(store=str(syn), enc_tokens=4)).dataset("train")
    k = 0
    i = int(full.indices[k])
    enc = st.read("vlm/enc", i)  # [L, S, Dc]
    n = int(st.read("vlm/enc_len", i))
    assert n > 4  # the cut matters for this sample
    assert full.data.plan["enc"] == "vlm/enc_mean" and cut.data.plan["enc"] == "vlm/enc"  # no cached mean serves a cut
    # the cached mean is over the unrounded states; the stored tokens are their bf16 rounding
    np.testing.assert_allclose(full[k]["enc_mean"].numpy(), enc[:, :n].mean(1), rtol=0, atol=2e-2)
    np.testing.assert_allclose(cut[k]["enc_mean"].numpy(), enc[:, :4].mean(1), rtol=1e-5, atol=1e-6)
    assert torch.equal(full[k]["ar_mean"], cut[k]["ar_mean"])  # the thinking stream is not cut
    cfg = TrainConfig(store=str(syn), enc_tokens=4, conditioning="xattn")
    mask = StoreData(cfg).dataset("train")[k]["enc_mask"]
    assert mask.sum() == 4 and mask[:4].all()


def test_full_attention_is_the_release_bidirectional_form():
    torch.manual_seed(0)
    causal = Predictor(in_dim=16, dim=32, depth=2, heads=2, grid=(2, 2), action_dim=3).eval()
    full = Predictor(in_dim=16, dim=32, depth=2, heads=2, grid=(2, 2), action_dim=3, attention="full").eval()
    full.load_state_dict(causal.state_dict())
    past, actions = torch.randn(2, 2, 4, 16), torch.randn(2, 5, 3)
    later = actions.clone()
    later[:, 4] += 5.0  # only the last predicted step's action changes
    with torch.no_grad():
        c0, c1 = causal(past, 3, actions=actions), causal(past, 3, actions=later)
        f0, f1 = full(past, 3, actions=actions), full(past, 3, actions=later)
    assert torch.allclose(c0[:, :2], c1[:, :2], atol=1e-6)  # causal: earlier predictions never see step 4
    assert not torch.allclose(f0[:, :2], f1[:, :2], atol=1e-3)  # full: every token sees every step
    with pytest.raises(Exception, match="--attention"):
        TrainConfig(attention="sideways").validate()


def test_rollout_persistence_copies_the_last_observed_block():
    from trainutil import SMALL, batch_for, layout
    from thinkjepa_train.world.model import WorldModel

    lay = layout(past_steps=2, future_steps=2, stored_future_steps=4, action_dim=3)
    m = WorldModel(TrainConfig(model="persistence", **SMALL), lay, "rollout")
    b = batch_for(lay)
    out = m.rollout(b, 2)["future_hat"]  # [B, 4, P, D]
    assert torch.equal(out[:, :2], b["past"]) and torch.equal(out[:, 2:], b["past"])


def test_vlm_only_is_the_guided_predictor_with_the_vjepa_input_zeroed():
    from trainutil import SMALL, batch_for, layout
    from thinkjepa_train.world.model import WorldModel

    for task in ("contact", "trajectory", "rollout"):
        lay = layout(stored_future_steps=4, action_dim=3 if task == "rollout" else 0)
        m = WorldModel(TrainConfig(model="vlm-only", **SMALL), lay, task).eval()
        assert m.predictor is not None and m.conditioner is not None and m.vlm_head is None
        b = batch_for(lay)
        other = {**b, "past": torch.randn_like(b["past"]), "future": torch.randn_like(b["future"])}
        with torch.no_grad():
            y, y2 = m(b), m(other)
            assert y["future_hat"].shape[-1] == lay.dim  # latent metrics exist
            for k in y:
                assert torch.equal(y[k], y2[k]), (task, k)  # nothing of V-JEPA reaches it
            if task == "rollout":
                assert m.rollout(b, 2)["future_hat"].shape == (3, 4, 4, 32)
    with pytest.raises(Exception, match="--conditioning"):
        TrainConfig(model="vlm-only", conditioning="none").validate()
    mlp = WorldModel(TrainConfig(model="vlm-mlp", **SMALL), lay, "contact")
    assert mlp.predictor is None and mlp.vlm_head is not None
    with pytest.raises(Exception, match="cannot roll out"):
        WorldModel(TrainConfig(model="vlm-mlp", **SMALL), lay, "rollout")


def test_streamed_metrics_equal_the_concatenated_ones():
    from thinkjepa_train.tasks.metrics import LatentSums, TrajectorySums, latent_metrics, trajectory_metrics

    rng = np.random.default_rng(0)
    p, t = rng.normal(size=(10, 3, 4, 8)).astype(np.float32), rng.normal(size=(10, 3, 4, 8)).astype(np.float32)
    tp, tg = rng.normal(size=(10, 6, 5, 3)) * 0.05, rng.normal(size=(10, 6, 5, 3)) * 0.05
    valid = rng.random((10, 6, 5)) > 0.3
    valid[2] = False  # a sample with nothing valid is left out, as in trajectory_metrics
    lat, traj = LatentSums(), TrajectorySums()
    for lo, hi in ((0, 3), (3, 4), (4, 10)):  # uneven batches
        lat.add(p[lo:hi], t[lo:hi])
        traj.add(tp[lo:hi], tg[lo:hi], valid[lo:hi])
    for k, v in latent_metrics(p, t).items():
        assert lat.result()[k] == pytest.approx(v, rel=1e-5), k
    for k, v in trajectory_metrics(tp, tg, valid).items():
        assert traj.result()[k] == pytest.approx(v, rel=1e-9), k
    np.testing.assert_allclose(np.concatenate(lat.per_sample_fd), np.linalg.norm(p - t, axis=-1).mean((1, 2)), rtol=1e-6)


def test_evaluation_does_not_depend_on_how_the_split_is_batched(syn, tmp_path):
    """Streamed metrics (reduced per batch, bounded memory) equal those of the split as one batch, which
    are the metrics of the concatenated outputs; only one float per sample is kept."""
    import dataclasses

    from thinkjepa_train.training.evaluate import evaluate
    from thinkjepa_train.training.fit import fit
    from trainutil import opened

    small = dict(dim=32, depth=2, heads=2, log_every=1000, batch_size=3)  # batches that split the shards unevenly
    fit(TrainConfig(store=str(syn), epochs=1, **small), tmp_path / "r", progress=False, echo=lambda *a: None)
    model, data, cfg = opened(tmp_path / "r", "last")
    streamed = evaluate(model, data, "all", torch.device("cpu"), cfg, keep=True)
    whole = evaluate(model, data, "all", torch.device("cpu"), dataclasses.replace(cfg, batch_size=streamed.samples), keep=True)
    assert set(streamed.arrays) == {"index", "prob", "label", "latent_fd"}  # no latents held
    assert streamed.metrics.keys() == whole.metrics.keys() and streamed.samples == whole.samples == len(data.indices("all"))
    for k, v in whole.metrics.items():
        assert streamed.metrics[k] == pytest.approx(v, rel=1e-5), k
    assert streamed.loss == pytest.approx(whole.loss, rel=1e-5)
    for k in streamed.arrays:
        np.testing.assert_allclose(streamed.arrays[k], whole.arrays[k], rtol=1e-5)


def test_thinking_span_is_found_across_the_prompt_and_the_generated_tokens():
    from thinkjepa_cache.store import thinking_span

    enc, ar = np.array([1, 2, 7, 0]), np.array([3, 4, 8, 5, 6, 0])  # prompt ends with <think>=7; </think>=8
    m_enc, m_ar = thinking_span(enc, 3, ar, 5, 7, 8)
    assert m_enc.tolist() == [False, False, True, False]
    assert m_ar.tolist() == [True, True, True, False, False, False]
    assert thinking_span(np.array([1]), 1, np.array([8, 5]), 2, 7, 8)[1].tolist() == [True, False]  # a lone closer


def test_think_span_removal_reads_the_cached_span_free_means_for_film(syn):
    from thinkjepa_cache.store import Store, thinking_span
    from thinkjepa_train.data.synthetic import THINK_IDS

    data = StoreData(TrainConfig(store=str(syn), drop_tokens="think-span"))
    assert data.plan == {"enc": "vlm/enc_mean_nospan", "ar": "vlm/ar_mean_nospan"} and "vlm/enc" not in data.reads
    ds, st = data.dataset("train"), Store.open(syn)
    for k in range(4):
        i = int(ds.indices[k])
        n_enc, n_ar = int(st.read("vlm/enc_len", i)), int(st.read("vlm/ar_len", i))
        span_enc, span_ar = thinking_span(st.read("vlm/enc_ids", i), n_enc, st.read("vlm/ar_ids", i), n_ar, *THINK_IDS)
        assert span_ar[0] and not span_ar[1:].any()  # the synthetic thinking stream closes the span at token 0
        item = ds[k]
        for stream, span, n in (("enc", span_enc, n_enc), ("ar", span_ar, n_ar)):
            tokens = st.read(f"vlm/{stream}", i)[:, :n][:, ~span[:n]]  # [L, kept, Dc], bf16-rounded
            np.testing.assert_allclose(item[f"{stream}_mean"].numpy(), tokens.mean(1), rtol=0, atol=2e-2)


def test_think_span_removal_hard_zeroes_the_span_for_xattn(syn):
    from thinkjepa_train.data.synthetic import THINK_IDS

    data = StoreData(TrainConfig(store=str(syn), drop_tokens="think-span", conditioning="xattn"))
    ds = data.dataset("train")
    k = next(k for k, i in enumerate(ds.indices) if data.small["ar_len"][i] > 2)
    i = int(ds.indices[k])
    n_enc, n_ar = int(data.small["enc_len"][i]), int(data.small["ar_len"][i])
    data.small["enc_ids"][i, n_enc - 1] = THINK_IDS[0]  # as the Thinking template does: the prompt opens <think>
    data.small["ar_ids"][i, :] = 50
    data.small["ar_ids"][i, 1] = THINK_IDS[1]  # generation closes the span at its second token
    item = ds[k]
    assert not item["enc_tok"][:, n_enc - 1].any() and not item["ar_tok"][:, :2].any()  # hard zeros
    assert item["ar_tok"][:, 2:n_ar].abs().sum() > 0
    assert item["ar_mask"].tolist() == [False, False] + [True] * (n_ar - 2) + [False] * (len(item["ar_mask"]) - n_ar)


def test_trajectory_targets_default_to_each_frames_camera_frame(tmp_path):
    from thinkjepa_cache.infra.errors import UserError
    from thinkjepa_cache.store import Store
    from thinkjepa_train.training.evaluate import evaluate
    from thinkjepa_train.training.fit import fit
    from trainutil import opened

    store = write_synthetic_store(tmp_path / "traj.zarr", task="trajectory")
    st = Store.open(store)
    small = dict(dim=32, depth=2, heads=2, log_every=1000, epochs=1)
    data = StoreData(TrainConfig(store=str(store), **small))
    item = data.dataset("train")[0]
    i = int(data.dataset("train").indices[0])
    cam, world = st.read("targets/trajectory_camera", i), st.read("targets/trajectory", i)
    np.testing.assert_array_equal(item["traj"].numpy(), cam[4:])  # the future frames, camera frame
    world_item = StoreData(TrainConfig(store=str(store), traj_frame="world", **small)).dataset("train")[0]
    np.testing.assert_array_equal(world_item["traj"].numpy(), world[4:])
    ade = {}
    for frame in ("camera", "world"):
        fit(TrainConfig(store=str(store), traj_frame=frame, **small), tmp_path / frame, progress=False, echo=lambda *a: None)
        model, d, cfg = opened(tmp_path / frame, "last")
        ade[frame] = evaluate(model, d, "test", torch.device("cpu"), cfg).metrics["ade"]
    assert ade["camera"] != pytest.approx(ade["world"], rel=1e-3)  # different quantities on moving cameras
    world_only = write_synthetic_store(tmp_path / "old.zarr", task="trajectory", world_only=True)
    with pytest.raises(UserError, match="--traj-frame world"):
        StoreData(TrainConfig(store=str(world_only), task="trajectory"))


def test_short_window_rollout_recipe_reports_every_horizon(tmp_path):
    """The paper's long-horizon setting in small: train on 1+1-step windows of a 2+2-step store, roll
    out recursively, and report A/F/Acc and the latent distances at each horizon."""
    from thinkjepa_train.training.evaluate import rollout_eval
    from thinkjepa_train.training.fit import fit
    from trainutil import opened

    store = write_synthetic_store(tmp_path / "traj.zarr", task="trajectory")
    cfg = TrainConfig(store=str(store), past_steps=1, future_steps=1, epochs=1, dim=32, depth=2, heads=2, log_every=1000)
    fit(cfg, tmp_path / "r", progress=False, echo=lambda *a: None)
    model, data, c = opened(tmp_path / "r", None)
    res = rollout_eval(model, data, "test", [2, 4, 8], torch.device("cpu"), c)
    assert res["block_frames"] == 2
    for h in ("2", "4"):
        assert set(res["horizons"][h]) == {"A", "F", "Acc", "latent_fd", "latent_sl1", "latent_cd"}
    assert res["horizons"]["4"]["A"] != res["horizons"]["2"]["A"]  # the second block is scored too
    assert "skipped" in res["horizons"]["8"]


def test_bad_predictor_sizes_and_rates_are_one_line_user_errors(syn, tmp_path, capsys):
    from conftest import run_main
    from thinkjepa_train.cli import main

    for argv, fragment in ((["--dim", "30", "--heads", "4"], "heads of even width"), (["--lr", "-1"], "--lr"),
                           (["--model", "vlm-only", "--conditioning", "none"], "--conditioning film"),
                           (["--traj-frame", "pixels"], "--traj-frame")):
        code, _, err = run_main(main, ["fit", "--store", syn, "--out", tmp_path / "r", "--no-progress", *argv], capsys)
        assert code == 2 and fragment in err and len(err.strip().splitlines()) == 1, (argv, err)
