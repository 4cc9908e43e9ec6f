"""Release compatibility, unit tier: each profile option against a hand-computed case, and the release's
splits (REFERENCE 4b; no release code is used here)."""

from __future__ import annotations

import math

import pytest
import torch

from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.models.guidance import Signature, block_level
from thinkjepa_train.models.heads import ReleaseTrajectoryHead
from thinkjepa_train.models.predictor import Predictor, apply_rope, rope_tables
from thinkjepa_train.training.fit import lr_factor
from thinkjepa_train.world.model import WorldModel, batch_mean_guidance

from trainutil import batch_for, layout

pytestmark = pytest.mark.unit


def profile(name: str, **kw) -> TrainConfig:
    return TrainConfig(**{**TrainConfig.from_file(name), **kw}).validate()


# ---- each option, by hand -------------------------------------------------------------------
def test_vjepa2_rotary_layout_on_a_two_token_example():
    """head_dim 12: each axis rotates 4 channels; V-JEPA 2 tiles the frequencies [1, 0.01] over them, so
    channels (0, 1) turn by 1 and 0.01 rad per position; the axial layout turns both by 1."""
    x = torch.arange(1.0, 13.0).reshape(1, 1, 1, 12).expand(1, 1, 2, 12)  # two tokens, the same vector
    cos, sin = rope_tables(2, (1, 1), 12, "vjepa2", "flat-v2")  # token 1 at (t, p, 0) = (1, 0, 0)
    out = apply_rope(x, cos, sin)[0, 0]
    torch.testing.assert_close(out[0], x[0, 0, 0])  # position 0: unrotated
    a, b = 1.0, 0.01  # the depth axis' tiled angles for channels 0..3: [1, 0.01, 1, 0.01]
    want = [1 * math.cos(a) - 2 * math.sin(a), 2 * math.cos(b) + 1 * math.sin(b),
            3 * math.cos(a) - 4 * math.sin(a), 4 * math.cos(b) + 3 * math.sin(b)]
    torch.testing.assert_close(out[1, :4], torch.tensor(want))
    torch.testing.assert_close(out[1, 4:], x[0, 0, 1, 4:])  # the h and w axes are at position 0
    # flat-v1 puts the step on the second axis while steps < tokens a step: 2 steps of 2 tokens, token 2
    # is (t // 2, t % 2, p) = (0, 1, 0), so channels 4..7 turn instead
    x4 = torch.arange(1.0, 13.0).reshape(1, 1, 1, 12).expand(1, 1, 4, 12)
    out_v1 = apply_rope(x4, *rope_tables(2, (1, 2), 12, "vjepa2", "flat-v1"))[0, 0]
    torch.testing.assert_close(out_v1[2, :4], x4[0, 0, 2, :4])
    torch.testing.assert_close(out_v1[2, 4:8], torch.tensor([5 * math.cos(a) - 6 * math.sin(a), 6 * math.cos(b) + 5 * math.sin(b),
                                                             7 * math.cos(a) - 8 * math.sin(a), 8 * math.cos(b) + 7 * math.sin(b)]))
    # ours: a pair shares one frequency: channels (0, 1) both turn by 1, (2, 3) both by 0.01
    axial = apply_rope(x, *rope_tables(2, (1, 1), 12, "axial", "grid"))[0, 0]
    want_axial = [1 * math.cos(a) - 2 * math.sin(a), 2 * math.cos(a) + 1 * math.sin(a),
                  3 * math.cos(b) - 4 * math.sin(b), 4 * math.cos(b) + 3 * math.sin(b)]
    torch.testing.assert_close(axial[1, :4], torch.tensor(want_axial))


def test_flat_positions_are_the_release_ones():
    from thinkjepa_train.models.predictor import token_positions

    t, y, x = token_positions(2, (2, 3), "grid")
    d1, h1, w1 = token_positions(2, (2, 3), "flat-v1")
    d2, h2, w2 = token_positions(2, (2, 3), "flat-v2")
    flat = torch.arange(12.0)  # n = t P + p, P = 6
    assert (d1 == 0).all() and torch.equal(h1, flat // 6) and torch.equal(w1, flat % 6)
    assert torch.equal(d2, flat // 6) and torch.equal(h2, flat % 6) and (w2 == 0).all()
    assert torch.equal(t, flat // 6) and torch.equal(y, flat % 6 // 3) and torch.equal(x, flat % 3)


def test_layer_map_for_fewer_layers_than_blocks():
    assert [block_level(i, 4, 2, "index") for i in range(4)] == [0, 1, None, None]
    assert [block_level(i, 4, 2, "pyramid") for i in range(4)] == [0, 0, 1, 1]
    assert [block_level(i, 12, 8, "pyramid") for i in range(12)] == [0, 1, 1, 2, 3, 3, 4, 4, 5, 6, 6, 7]
    # index: blocks past the last level get one constant, the same for every sample
    lay = layout(vlm_layers=(0, 4))
    cfg = profile("release-v1", dim=32, depth=4, heads=2, dropout=0.0, drop_path=0.0)
    m = WorldModel(cfg, lay, "trajectory").eval()
    batch = batch_for(lay, b=3)
    batch.update(enc_count=torch.tensor([12.0, 12.0, 12.0]), ar_count=torch.tensor([6.0, 6.0, 6.0]))
    m.cfg.guidance_batch_mean = False  # per sample here, so samples differ where a level is read
    with torch.no_grad():
        m.conditioner.gates.fill_(0.5)  # open the gates (0 at init)
    g = m.guidance(batch)
    gamma = [g.for_block(i)["film"][0] for i in range(4)]
    assert not torch.allclose(gamma[1][0], gamma[1][1])
    for i in (2, 3):
        torch.testing.assert_close(gamma[i][0], gamma[i][1])
        torch.testing.assert_close(gamma[i][0], gamma[i][2])


def test_four_part_signature_with_one_stream():
    torch.manual_seed(0)
    for stream in ("enc", "ar"):
        sig = Signature(5, 3, [stream], adapters="separate", signature="four")
        x = torch.randn(2, 1, 5)
        o = getattr(sig, f"{stream}_proj")(x)
        zero = torch.zeros_like(o)
        want = torch.cat([o, zero, o.abs(), zero] if stream == "enc" else [zero, o, o.abs(), zero], dim=-1)
        torch.testing.assert_close(sig({f"{stream}_mean": x}), want)
        assert sig.out_dim == 12
    assert Signature(5, 3, ["enc"]).out_dim == 3  # ours: the stream alone


def test_batch_mean_is_v1s_padded_batch_average():
    """v1 averages the zero-padded tokens over the batch, then takes the mean over positions any sample fills."""
    g = torch.Generator().manual_seed(1)
    n = torch.tensor([5, 2, 3])
    tok = torch.randn(3, 2, 5, 4, generator=g) * (torch.arange(5)[None, :] < n[:, None])[:, None, :, None]  # [B, L, S, Dc]
    want = tok.mean(0)[:, :5].sum(1) / 5  # union of positions: the first 5
    batch = {"enc_mean": tok.sum(2) / n[:, None, None], "enc_count": n.float()}
    got = batch_mean_guidance(batch, ["enc"])["enc_mean"]
    for b in range(3):
        torch.testing.assert_close(got[b], want)


def test_release_block_details_and_init():
    p = Predictor(8, 24, 3, 2, (2, 2), dropout=0.1, norm_eps=1e-6, drop_path=0.1, init="release")
    assert p.norm.eps == 1e-6 and all(b.norm1.eps == 1e-6 for b in p.blocks)
    assert [round(b.drop_path.p, 6) for b in p.blocks] == [0.0, 0.05, 0.1]
    assert torch.count_nonzero(p.mask_token) == 0 and all(torch.count_nonzero(b.attn.qkv.bias) == 0 for b in p.blocks)
    big = Predictor(8, 384, 4, 6, (2, 2), init="release")
    for i, b in enumerate(big.blocks):  # trunc-normal 0.02, residual projections / sqrt(2 (i + 1))
        assert abs(float(b.attn.qkv.weight.detach().std()) - 0.02) < 0.002
        assert abs(float(b.attn.proj.weight.detach().std()) - 0.02 / math.sqrt(2 * (i + 1))) < 0.002
    # evaluation is deterministic in every profile (the release keeps attention dropout on at eval: not here)
    p.eval()
    x = torch.randn(2, 2, 4, 8)
    torch.testing.assert_close(p(x, 2), p(x, 2), rtol=0, atol=0)


def test_release_schedule():
    cfg = TrainConfig(schedule="release", epochs=9)
    assert [lr_factor(0, 100, cfg, e, head=True) for e in (0, 2, 3, 5, 6, 8)] == [1.0, 1.0, 0.1, 0.1, 0.1 ** 2, 0.1 ** 2]
    assert all(lr_factor(s, 100, cfg, e, head=False) == 1.0 for s, e in ((0, 0), (99, 8)))  # no warmup, constant


def test_release_head_names_and_outputs():
    head = ReleaseTrajectoryHead(1024, 64, 32, 52, pool=True)
    shapes = {k: tuple(v.shape) for k, v in head.state_dict().items()}
    assert len(shapes) == 17 and shapes["token_query"] == (1, 1, 1024) and shapes["fc_out.weight"] == (156, 1024)
    assert shapes["token_attn.in_proj_weight"] == (3072, 1024) and "temporal_mlp.3.weight" in shapes
    small = ReleaseTrajectoryHead(16, 8, 4, 3, pool=True).eval()
    assert small(torch.randn(2, 8, 5, 16)).shape == (2, 4, 3, 3)
    with pytest.raises(Exception, match="do not divide"):
        ReleaseTrajectoryHead(16, 6, 4, 3, pool=False)


def test_frames_view_splits_each_tubelet_into_frames():
    lay = layout(grid=(2, 2), patches=4, frames_per_step=2)
    m = WorldModel(profile("release-v2", dim=32, depth=2, heads=2), lay, "trajectory")
    assert (m.layout.past_steps, m.layout.patches, m.layout.grid) == (4, 2, (1, 2))
    x = torch.randn(3, 2, 4, 32)
    v = m.to_view(x)
    assert v.shape == (3, 4, 2, 32) and torch.equal(v[:, 0], x[:, 0, :2]) and torch.equal(v[:, 1], x[:, 0, 2:])
    assert torch.equal(m.from_view(v), x)
    out = m.eval()(batch_for(lay))
    assert out["future_hat"].shape == (3, 2, 4, 32) and out["traj"].shape == (3, 4, 4, 3)


# ---- the release's splits -------------------------------------------------------------------
def split_rows(groups: dict[str, int]) -> list[dict]:
    return [{"sample_id": f"part1/{g}/{i}", "video": f"part1/{g}/{i}.mp4", "group": g, "label": -1, "split": "train"}
            for g, n in groups.items() for i in range(n)]


def test_release_v1_split_is_a_seeded_shuffle_of_sorted_paths():
    import random

    from thinkjepa_cache.datasets.manifest import release_split

    rows = split_rows({"fold": 7, "pour": 5, "stack": 8})
    out = release_split(rows, "release-v1", 0.9, 42)
    names = sorted(r["video"] for r in rows)
    random.Random(42).shuffle(names)
    assert [r["video"] for r in out] == names
    assert [r["split"] for r in out] == ["train"] * 18 + ["test"] * 2  # int(20 * 0.9) = 18
    assert release_split(rows[:1], "release-v1", 0.9, 42)[0]["split"] == "train"


def test_release_v2_split_deals_a_subset_and_keeps_task_groups_whole():
    from thinkjepa_cache.datasets.manifest import release_split

    rows = split_rows({f"task{k}": 3 + k for k in range(8)})  # 52 samples in 8 groups
    out = release_split(rows, "release-v2", 0.9, 42, subset=40)
    assert len(out) == 40 and len({r["video"] for r in out}) == 40
    by_group: dict[str, set] = {}
    for r in out:
        by_group.setdefault(r["group"], set()).add(r["split"])
    assert all(len(s) == 1 for s in by_group.values())  # whole groups
    n_train = sum(r["split"] == "train" for r in out)
    assert 0 < n_train < 40
    # round-robin: 5 full rounds take 37 (groups of 3 and 4 run out), the sixth round's first 3 groups the rest
    counts = {g: sum(r["group"] == g for r in out) for g in by_group}
    sizes = {f"task{k}": 3 + k for k in range(8)}
    assert all(counts[g] == sizes[g] for g in ("task0", "task1", "task2"))
    assert sorted(counts[g] for g in sizes if sizes[g] > 5) == [5, 5, 6, 6, 6]
    assert out == release_split(rows, "release-v2", 0.9, 42, subset=40)  # deterministic




def test_predict_change_starts_from_persistence():
    """--predict-change: each predicted step is the last context latent plus the predictor's output, so a
    predictor that outputs nothing predicts persistence; without it, it predicts zeros."""
    lay = layout()
    batch = batch_for(lay, b=2)
    for change in (False, True):
        m = WorldModel(TrainConfig(dim=32, depth=1, heads=2, conditioning="none", predict_change=change).validate(),
                       lay, "contact").eval()
        m.predictor.forward = lambda past, steps, guidance, actions=None, prefix=None: torch.zeros(
            past.shape[0], steps, *past.shape[2:])
        with torch.no_grad():
            hat = m(batch)["future_hat"]  # [B, tf, P, D]
        want = batch["past"][:, -1:].expand_as(hat) if change else torch.zeros_like(hat)
        torch.testing.assert_close(hat, want.to(hat.dtype))
    untrained = WorldModel(TrainConfig(dim=32, depth=1, heads=2, conditioning="none", predict_change=True).validate(), lay,
                           "contact").eval()
    with torch.no_grad():  # the change's output layer starts at zero: the untrained model is persistence
        torch.testing.assert_close(untrained(batch)["future_hat"], batch["past"][:, -1:].expand_as(hat).to(hat.dtype))
    with pytest.raises(Exception, match="--predict-change needs --model jepa"):
        TrainConfig(model="persistence", predict_change=True).validate()
