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
