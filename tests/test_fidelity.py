"""Paper and release fidelity of stage two: prefill truncation as a flag, the release's attention."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from thinkjepa_train.config import TrainConfig
from thinkjepa_train.data import StoreData
from thinkjepa_train.models.predictor import Predictor
from thinkjepa_train.synthetic import write_synthetic_store


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("fid") / "syn.zarr")


def test_enc_tokens_uses_only_the_first_n_prefill_tokens(syn):
    from thinkjepa_cache.store import Store

    st = Store.open(syn)
    full = StoreData(TrainConfig(store=str(syn))).dataset("train")
    cut = StoreData(TrainConfig(store=str(syn), enc_tokens=4)).dataset("train")
    k = 0
    i = int(full.indices[k])
    enc = st.read("vlm/enc", i)  # [L, S, Dc]
    n = int(st.array("vlm/enc_len")[i])
    assert n > 4  # the cut matters for this sample
    np.testing.assert_allclose(full[k]["enc_mean"].numpy(), enc[:, :n].mean(1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cut[k]["enc_mean"].numpy(), enc[:, :4].mean(1), rtol=1e-5, atol=1e-6)
    assert torch.equal(full[k]["ar_mean"], cut[k]["ar_mean"])  # the thinking stream is not cut
    cfg = TrainConfig(store=str(syn), enc_tokens=4, conditioning="xattn")
    mask = StoreData(cfg).dataset("train")[k]["enc_mask"]
    assert mask.sum() == 4 and mask[:4].all()


def test_full_attention_is_the_release_bidirectional_form():
    torch.manual_seed(0)
    causal = Predictor(in_dim=16, dim=32, depth=2, heads=2, grid=(2, 2)).eval()
    full = Predictor(in_dim=16, dim=32, depth=2, heads=2, grid=(2, 2), attention="full").eval()
    full.load_state_dict(causal.state_dict())
    past = torch.randn(2, 3, 4, 16)
    later = past.clone()
    later[:, 2] += 5.0  # only the last context step changes
    with torch.no_grad():
        c0, c1 = causal(past, 2, all_positions=True), causal(later, 2, all_positions=True)
        f0, f1 = full(past, 2, all_positions=True), full(later, 2, all_positions=True)
    assert torch.allclose(c0[:, :2], c1[:, :2], atol=1e-6)  # causal: steps 0-1 never see step 2
    assert not torch.allclose(f0[:, :2], f1[:, :2], atol=1e-3)  # full: every token sees every step
    with pytest.raises(Exception, match="--attention"):
        TrainConfig(attention="sideways").validate()


def test_rollout_persistence_copies_the_last_observed_block():
    from test_train import SMALL, batch_for, layout
    from thinkjepa_train.models.world import WorldModel

    lay = layout(past_steps=2, future_steps=2, stored_future_steps=4, action_dim=3)
    m = WorldModel(TrainConfig(model="persistence", **SMALL), lay, "rollout")
    b = batch_for(lay)
    out = m.rollout(b, 2)["future_hat"]  # [B, 4, P, D]
    assert torch.equal(out[:, :2], b["past"]) and torch.equal(out[:, 2:], b["past"])


def test_vlm_only_is_the_guided_predictor_with_the_vjepa_input_zeroed():
    from test_train import SMALL, batch_for, layout
    from thinkjepa_train.models.world import WorldModel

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
