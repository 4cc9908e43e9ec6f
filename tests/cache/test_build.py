"""Stage one: store contents, leakage, parity with the models, determinism, resume, failures."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import dask.array as da
import numpy as np
import pytest
import torch
import zarr

from conftest import REPO, sim_rows
from storeutil import assert_same as _assert_same_arrays
from storeutil import contents as _arrays
from thinkjepa_cache.build.builder import Models, run_build
from thinkjepa_cache.encoders.resolve import resolve_models
from thinkjepa_cache.formats.pipeline import load_pipeline_file
from thinkjepa_cache.formats.preprocess import qwen_patchify, smart_resize, vjepa_pixels
from thinkjepa_cache.formats.video import read_frames, write_mp4
from thinkjepa_cache.store import Store, dask_array
from thinkjepa_cache.tools.inspection import verify_store

pytestmark = pytest.mark.integration






@pytest.mark.lowest
def test_store_verifies_and_reads_with_dask(sim_store, cache_cli):
    code, out, _ = cache_cli("verify", sim_store)
    assert code == 0 and "24 committed samples checked, 0 problem(s)" in out
    st = Store.open(sim_store)
    assert st.attrs["layers"] == [0, 4, 8, 12, 16, 20, 24, 27]
    assert st.attrs["models"]["vlm"]["sha256"]
    for name in st.array_names():
        raw = da.from_zarr(zarr.open_group(str(sim_store), mode="r")[name])
        assert raw.shape == st.shape(name)
        x = dask_array(sim_store, name).compute()
        assert x.shape == st.shape(name)
        if st.on_disk(name)[1] == "bfloat16":
            assert x.dtype == np.float32 and np.isfinite(x).all()
    past = dask_array(sim_store, "vjepa/past")
    assert past.shape == (24, 4, 16, 96)  # [N, Tp/2, P, D]
    assert float(abs(past).mean().compute()) > 0
    code, out, _ = cache_cli("info", sim_store)
    assert code == 0 and "24 done, 0 failed" in out and "vjepa/past" in out
    code, out, _ = cache_cli("inspect", sim_store)
    assert code == 0 and "dask_array" in out


def test_recorded_indices_respect_the_boundary(sim_store):
    st = Store.open(sim_store)
    b = st.read("frames/boundary", slice(None))
    assert (st.read("frames/past", slice(None)).max(1) < b).all()
    assert (st.read("frames/vlm", slice(None)).max(1) < b).all()
    assert (st.read("frames/future", slice(None)).min(1) >= b).all()
    labels = st.read("targets/contact", slice(None))
    assert 0.35 <= labels.mean() <= 0.65


def _one_video_dataset(tmp_path, name, frames, fps=30):
    root = tmp_path / name
    (root / "Drop" / "mp4s-redyellow").mkdir(parents=True)
    write_mp4(root / "Drop" / "mp4s-redyellow" / "drop_0000.mp4", frames, fps, lossless=True)
    (root / "labels.csv").write_text(",ground truth outcome\ndrop_0000,True\n")
    return root


def test_no_leakage_future_frames_change_nothing_observed(sim_root, pipe, tiny_models, tmp_path):
    frames = read_frames(sim_root / "Drop" / "mp4s-redyellow" / "drop_0000.mp4", np.arange(48))
    boundary = 24
    changed = frames.copy()
    changed[boundary:] = np.random.default_rng(0).integers(0, 256, changed[boundary:].shape, dtype=np.uint8)
    ra, rb = _one_video_dataset(tmp_path, "a", frames), _one_video_dataset(tmp_path, "b", changed)
    # the lossless videos decode to identical observed frames and different future ones
    assert np.array_equal(read_frames(ra / "Drop/mp4s-redyellow/drop_0000.mp4", np.arange(24)),
                          read_frames(rb / "Drop/mp4s-redyellow/drop_0000.mp4", np.arange(24)))
    out = {}
    for name, root in (("a", ra), ("b", rb)):
        run_build(pipe, sim_rows(root, pipe), root, tmp_path / f"{name}.zarr", tiny_models, decode_workers=0)
        out[name] = _arrays(tmp_path / f"{name}.zarr")
    assert out["a"]["frames/boundary"][0] == boundary
    for k in out["a"]:
        if k.startswith("vlm/") or k == "vjepa/past" or k.startswith("frames/"):
            assert np.array_equal(out["a"][k], out["b"][k]), f"{k} changed when only future frames changed"
    assert not np.array_equal(out["a"]["vjepa/future"], out["b"]["vjepa/future"])


@pytest.fixture(scope="module")
def exact_store(sim_root, tiny_models, tmp_path_factory):
    """Two samples, float32 on disk, batch 1: stored values must equal the models' own outputs exactly."""
    tmp = tmp_path_factory.mktemp("exact")
    text = (REPO / "pipelines" / "physion-sim.toml").read_text()
    text = text.replace('dtype = "bfloat16"', 'dtype = "float32"').replace("shard_samples = 8", "shard_samples = 2")
    text = text.replace("batch_size = 8", "batch_size = 1").replace("batch_size = 4", "batch_size = 1")
    (tmp / "exact.toml").write_text(text)
    p = load_pipeline_file(tmp / "exact.toml")
    models = Models(resolve_models(p, "tiny"), p, torch.device("cpu"), torch.float32)
    rows = sim_rows(sim_root, p)
    run_build(p, rows, sim_root, tmp / "exact.zarr", models, limit=2, decode_workers=0)
    return p, models, rows, tmp / "exact.zarr"


@pytest.mark.lowest
def test_vjepa_parity(exact_store, sim_root):
    from transformers import VJEPA2Model

    p, models, rows, path = exact_store
    st = Store.open(path)
    past_idx, fut_idx = st.read("frames/past", 0), st.read("frames/future", 0)
    frames = torch.from_numpy(read_frames(sim_root / rows[0]["video"], np.concatenate([past_idx, fut_idx])))
    ref = VJEPA2Model.from_pretrained(models.vjepa.model.name_or_path).eval()
    with torch.no_grad():
        for idx, name in ((slice(0, 8), "vjepa/past"), (slice(8, 16), "vjepa/future")):
            out = ref(pixel_values_videos=vjepa_pixels(frames[None, idx], ref.config.crop_size), skip_predictor=True)
            expect = out.last_hidden_state.reshape(1, 4, 16, 96)[0]  # [T/2, P, D]
            assert torch.equal(torch.from_numpy(st.read(name, 0)), expect), name


@pytest.mark.lowest
def test_vlm_parity_with_generation_raw_layer_outputs(exact_store, sim_root):
    """Stored layer l = the raw output of decoder layer l, as a forward hook sees it during generation
    (the release's definition): the prefill for enc, one state per fed-back generated token for ar."""
    p, models, rows, path = exact_store
    st = Store.open(path)
    th = models.vlm
    vlm_idx = st.read("frames/vlm", 0)
    frames = torch.from_numpy(read_frames(sim_root / rows[0]["video"], vlm_idx))[None]
    px, grid = th.pixels(frames)
    ids = torch.tensor([th.prompt_ids(vlm_idx, float(st.read("meta/fps", 0)), grid)])
    mm = (ids == th.video_id).int() * 2
    decoder = th.model.model.language_model.layers
    calls: dict[int, list] = {l: [] for l in p.vlm.layers}
    hooks = [decoder[l].register_forward_hook(lambda m, a, out, l=l: calls[l].append(out[0] if isinstance(out, tuple) else out))
             for l in p.vlm.layers]
    try:
        with torch.no_grad():
            g = th.model.generate(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values_videos=px[0],
                                  video_grid_thw=torch.tensor([grid]), mm_token_type_ids=mm,
                                  max_new_tokens=p.vlm.max_new_tokens, do_sample=False, output_hidden_states=True,
                                  return_dict_in_generate=True)
    finally:
        for h in hooks:
            h.remove()
    s_len, a_len = int(st.read("vlm/enc_len", 0)), int(st.read("vlm/ar_len", 0))
    generated = g.sequences.shape[1] - s_len
    assert s_len == ids.shape[1]
    assert a_len == generated - 1  # the last generated token is never fed back: no state for it
    assert st.read("vlm/enc_ids", 0)[:s_len].tolist() == ids[0].tolist()
    assert st.read("vlm/ar_ids", 0)[:a_len].tolist() == g.sequences[0, s_len:s_len + a_len].tolist()
    enc, ar = st.read("vlm/enc", 0), st.read("vlm/ar", 0)  # [L, S_max, Dc], [L, A_max, Dc]
    assert ar.shape[1] == p.vlm.max_new_tokens - 1
    assert not enc[:, s_len:].any() and not ar[:, a_len:].any()  # padding is zeros
    last = th.num_layers - 1
    for j, layer in enumerate(p.vlm.layers):
        np.testing.assert_allclose(enc[j, :s_len], calls[layer][0][0].numpy(), atol=2e-5)  # the prefill call
        for k in range(a_len):  # decode call k+1 feeds generated token k
            np.testing.assert_allclose(ar[j, k], calls[layer][k + 1][0, -1].numpy(), atol=2e-5)
        normed = g.hidden_states[0][layer + 1][0].numpy()  # transformers' hidden_states
        if layer == last:  # ... is after the final RMSNorm for the last layer: not what the release caches
            assert not np.allclose(enc[j, :s_len], normed, atol=1e-3)
        else:
            np.testing.assert_allclose(enc[j, :s_len], normed, atol=2e-5)
    assert last in p.vlm.layers


@pytest.mark.lowest
def test_qwen_patchify_and_resize_match_transformers():
    import transformers.models.qwen3_vl.video_processing_qwen3_vl as vp

    if not hasattr(vp.Qwen3VLVideoProcessor, "patchify"):
        pytest.skip("this transformers inlines the patchify (transformers >= 5.15 has it as a function to compare with)")
    x = torch.randn(2, 5, 3, 64, 96)
    ours = qwen_patchify(x, 16, 2, 2)
    theirs, gt, gh, gw = vp.Qwen3VLVideoProcessor.patchify(None, x, patch_size=16, merge_size=2, temporal_patch_size=2)
    assert torch.equal(ours, theirs) and (gt, gh, gw) == (3, 4, 6)
    for t, h, w in [(32, 256, 256), (8, 64, 64), (16, 1080, 1920), (4, 20, 300), (64, 512, 512)]:
        assert smart_resize(t, h, w, 2, 32, 4096, 25165824) == vp.smart_resize(t, h, w, 2, 32, 4096, 25165824)


def test_full_video_processor_parity_where_torchvision_works():
    pytest.importorskip("torchvision", reason="transformers' video processors need a working torchvision")
    from transformers import Qwen3VLVideoProcessor

    from thinkjepa_cache.formats.preprocess import qwen_pixels

    frames = torch.randint(0, 256, (1, 8, 64, 64, 3), dtype=torch.uint8)
    proc = Qwen3VLVideoProcessor(size={"shortest_edge": 4096, "longest_edge": 25165824}, do_sample_frames=False)
    ref = proc(videos=[frames[0].permute(0, 3, 1, 2)], return_tensors="pt", cap_pixels_per_frame=False)
    ours, grid = qwen_pixels(frames, 64, 16, 2, 2, 4096, 25165824)
    assert tuple(ref["video_grid_thw"][0].tolist()) == grid
    torch.testing.assert_close(ours[0], ref["pixel_values_videos"])


@pytest.mark.lowest
def test_two_builds_are_identical(sim_root, sim_store, pipe, tiny_models, tmp_path):
    run_build(pipe, sim_rows(sim_root, pipe), sim_root, tmp_path / "again.zarr", tiny_models, decode_workers=2)
    _assert_same_arrays(_arrays(sim_store), _arrays(tmp_path / "again.zarr"))


@pytest.mark.parametrize("kill_after", [0, 8, 16], ids=["before-any-commit", "after-shard-1", "after-shard-2"])
def test_sigkill_then_resume_equals_clean_build(sim_root, sim_store, tmp_path, kill_after, cache_cli):
    store = tmp_path / "killed.zarr"
    cmd = [sys.executable, "-m", "thinkjepa_cache", "build", "--dataset", "physion-sim", "--root", str(sim_root),
           "--store", str(store), "--models", "tiny", "--no-progress", "--decode-workers", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=os.environ.copy())
    deadline = time.time() + 120
    killed_mid = False
    while time.time() < deadline and proc.poll() is None:
        try:
            done = zarr.open_group(str(store), mode="r")["done"][:]
            if kill_after <= done.sum() < 24:
                os.kill(proc.pid, signal.SIGKILL)
                killed_mid = True
                break
        except Exception:
            pass
        time.sleep(0.05)
    proc.wait()
    assert killed_mid, "the build finished before it could be killed"
    partial = zarr.open_group(str(store), mode="r")["done"][:]
    assert kill_after <= partial.sum() < 24
    code, out, err = cache_cli(*cmd[3:])  # the rerun, in-process: the same command line
    assert code == 0, err
    assert f"{int(partial.sum())} already done" in out
    _assert_same_arrays(_arrays(sim_store), _arrays(store))


def test_broken_videos_are_recorded_failures(sim_root, sim_store, pipe, tiny_models, tmp_path, cache_cli):
    root = tmp_path / "broken"
    shutil.copytree(sim_root, root)
    vids = root / "Collide" / "mp4s-redyellow"
    (vids / "collide_0000.mp4").write_bytes(b"")  # zero bytes
    data = (vids / "collide_0001.mp4").read_bytes()
    (vids / "collide_0001.mp4").write_bytes(data[: len(data) // 3])  # truncated
    (vids / "collide_0002.mp4").write_bytes(b"this is not a video at all" * 100)
    write_mp4(vids / "collide_0003.mp4", np.zeros((10, 64, 64, 3), np.uint8), 30)  # too short
    store = tmp_path / "b.zarr"
    code, out, _ = cache_cli("build", "--dataset", "physion-sim", "--root", root, "--store", store, "--models", "tiny",
                             "--no-progress", "--decode-workers", "0")
    assert code == 3
    assert "20 samples written" in out and "4 failed" in out
    st = Store.open(store)
    fails = st.failures()
    ids = st.strings("sample_id")
    assert sorted(ids[i] for i in fails) == [f"Collide/collide_000{k}" for k in range(4)]
    assert "collide_0000.mp4" in fails[int(np.flatnonzero(ids == "Collide/collide_0000")[0])]
    assert "frames" in fails[int(np.flatnonzero(ids == "Collide/collide_0003")[0])]
    good = _arrays(sim_store)
    got = _arrays(store)
    ok = np.flatnonzero(st.done_mask())
    assert len(ok) == 20
    for k in ("vjepa/past", "vjepa/future", "vlm/enc", "vlm/ar", "targets/contact"):
        assert np.array_equal(got[k][ok], good[k][ok]), k
    assert verify_store(store)[0] == []
    code, out, _ = cache_cli("build", "--dataset", "physion-sim", "--root", root, "--store", store, "--models", "tiny",
                             "--no-progress")
    assert code == 3 and "0 samples written, 20 already done" in out  # failures are not retried by default


def test_changed_config_refuses_with_the_difference(sim_root, sim_store, cache_cli, tmp_path):
    store = tmp_path / "c.zarr"
    shutil.copytree(sim_store, store)
    code, _, err = cache_cli("build", "--dataset", "physion-sim", "--root", sim_root, "--store", store,
                             "--models", "tiny", "--dtype", "bfloat16", "--no-progress")
    assert code == 2 and "compute_dtype" in err and "--overwrite" in err and len(err.strip().splitlines()) == 1


def test_incompatible_stores_stop_clearly(sim_store, tmp_path, cache_cli):
    bad = tmp_path / "newer.zarr"
    shutil.copytree(sim_store, bad)
    g = zarr.open_group(str(bad), mode="r+")
    g.attrs["format_version"] = 99
    code, _, err = cache_cli("verify", bad)
    assert code == 2 and "newer than this thinkjepa supports" in err
    code, _, err = cache_cli("info", tmp_path)
    assert code == 2 and "not a thinkjepa store" in err


def test_missing_chunk_fails_verify(sim_store, tmp_path, cache_cli):
    bad = tmp_path / "holes.zarr"
    shutil.copytree(sim_store, bad)
    chunk = next((bad / "vjepa" / "past" / "c").rglob("*"))
    while chunk.is_dir():
        chunk = next(chunk.iterdir())
    chunk.unlink()
    code, out, _ = cache_cli("verify", bad)
    assert code == 1 and "problem(s)" in out and "vjepa/past" in out


def test_missing_root_and_default_simulation(tmp_path, cache_cli, monkeypatch):
    code, _, err = cache_cli("build", "--dataset", "physion", "--root", tmp_path / "none", "--store", tmp_path / "s.zarr",
                             "--models", "tiny")  # (paper models that are missing would be reported first)
    assert code == 2 and "THINKJEPA_DATA_PHYSION" in err and "Physion" in err
    text = (REPO / "pipelines" / "physion-sim.toml").read_text().replace("per_scenario = 32", "per_scenario = 1")
    text = text.replace('scenarios = ["collide", "roll", "drop", "dominoes", "support", "contain"]', 'scenarios = ["drop", "roll"]')
    text = text.replace('data_dir = "data/physion-sim"', f'data_dir = "{tmp_path / "auto"}"')
    (tmp_path / "p.toml").write_text(text)
    code, out, err = cache_cli("build", "--dataset", tmp_path / "p.toml", "--store", tmp_path / "auto.zarr", "--no-progress")
    assert code == 0, err
    assert "simulating" in err and (tmp_path / "auto" / "labels.csv").is_file() and "2 samples written" in out


def test_vlm_batch_with_left_padding_matches_one_clip_at_a_time(tiny_models):
    """Prompts of different lengths (timestamps of another width) batched with left padding give the
    states and tokens that each clip gets alone."""
    vlm = tiny_models.vlm
    rng = np.random.default_rng(0)
    frames = torch.from_numpy(rng.integers(0, 255, (2, 8, 64, 64, 3), dtype=np.uint8))
    idx = [np.arange(0, 16, 2), np.arange(0, 160, 20)]
    fps = [30.0, 3.0]  # "<0.5 seconds>" vs "<45.0 seconds>": the second prompt is longer
    assert len(vlm.prompt_ids(idx[0], fps[0], vlm.grid(8))) != len(vlm.prompt_ids(idx[1], fps[1], vlm.grid(8)))
    both = vlm.run(frames, idx, fps)
    for i in range(2):
        alone = vlm.run(frames[i:i + 1], [idx[i]], [fps[i]])[0]
        assert torch.equal(both[i].enc_ids, alone.enc_ids) and torch.equal(both[i].ar_ids, alone.ar_ids)
        torch.testing.assert_close(both[i].enc, alone.enc, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(both[i].ar, alone.ar, atol=1e-4, rtol=1e-4)


def test_vision_tokens_and_deepstack_features_when_kept(sim_root, sim_store, pipe, tmp_path):
    """vlm.keep_vision stores the vision tower's merged tokens and deepstack features; they equal the
    model's own get_video_features for the same frames, and nothing else in the store changes."""
    import dataclasses

    from thinkjepa_cache.formats.preprocess import qwen_pixels

    keep = dataclasses.replace(pipe, vlm=dataclasses.replace(pipe.vlm, keep_vision=True))
    models = Models(resolve_models(keep, "tiny"), keep, torch.device("cpu"), torch.float32)
    store = tmp_path / "vision.zarr"
    run_build(keep, sim_rows(sim_root, keep), sim_root, store, models, limit=8, decode_workers=0)
    st, ref = Store.open(store), Store.open(sim_store)
    vlm = models.vlm
    s_vis, k = vlm.vision_shape(keep.sampling.vlm_frames)
    assert st.shape("vlm/vision")[1:] == (s_vis, vlm.dim) and st.shape("vlm/deepstack")[1:] == (k, s_vis, vlm.dim)
    for name in ("vjepa/past", "vlm/enc", "vlm/ar", "vlm/enc_ids"):
        assert np.array_equal(st.read(name, slice(0, 8)), ref.read(name, slice(0, 8))), name
    frames = read_frames(sim_root / sim_rows(sim_root, keep)[0]["video"], st.read("frames/vlm", 0))
    px, grid = qwen_pixels(torch.from_numpy(frames)[None], keep.vlm.frame_size, vlm.patch, vlm.merge, vlm.temporal,
                           keep.vlm.min_pixels, keep.vlm.max_pixels)
    with torch.no_grad():
        out = vlm.model.model.get_video_features(px.reshape(-1, px.shape[-1]), torch.tensor([grid]))
    bf16 = lambda t: t.to(torch.bfloat16).float().numpy()  # noqa: E731  (the store's dtype)
    (merged,) = out.pooler_output  # one video: transformers returns the per-video split
    np.testing.assert_array_equal(st.read("vlm/vision", 0), bf16(merged))
    # per level: this video's [S_vis, Dc] (newer transformers split the levels per video, 5.4 does not)
    levels = [f[0] if isinstance(f, (list, tuple)) or f.dim() == 3 else f for f in out.deepstack_features]
    np.testing.assert_array_equal(st.read("vlm/deepstack", 0), bf16(torch.stack(levels)))
    # direct visual conditioning trains from those tokens (film over their mean, xattn over the tokens)
    from thinkjepa_cache.infra.errors import UserError
    from thinkjepa_train.config.settings import TrainConfig
    from thinkjepa_train.data.samples import StoreData
    from thinkjepa_train.training.fit import fit

    for cond in ("film", "xattn"):
        cfg = TrainConfig(store=str(store), sources=["vision"], conditioning=cond, epochs=1, eval_split="all",
                          dim=32, depth=2, heads=2)
        data = StoreData(cfg)
        item = data.dataset("all")[0]
        key = "vision_tok" if cond == "xattn" else "vision_mean"
        assert item[key].shape == ((1, s_vis, vlm.dim) if cond == "xattn" else (1, vlm.dim))
        assert data.layout.vlm_layers == () and data.layout.vlm_dim == vlm.dim
        m = fit(cfg, tmp_path / f"vision-{cond}", progress=False, echo=lambda *a: None).metrics
        assert len(m["guidance"]) == 2
    with pytest.raises(UserError, match="vlm.keep_vision"):
        StoreData(TrainConfig(store=str(sim_store), sources=["vision"]))


def test_vlm_without_deepstack_changes_layers_after_the_injection_only(sim_root, sim_store, pipe, tmp_path):
    """vlm.deepstack = false: decoder layer 0's output (computed before any deepstack addition) is
    unchanged, later layers differ, V-JEPA is untouched; the store records the setting."""
    import dataclasses

    off = dataclasses.replace(pipe, vlm=dataclasses.replace(pipe.vlm, deepstack=False))
    models = Models(resolve_models(off, "tiny"), off, torch.device("cpu"), torch.float32)
    store = tmp_path / "nodeep.zarr"
    run_build(off, sim_rows(sim_root, off), sim_root, store, models, limit=8, decode_workers=0)
    st, ref = Store.open(store), Store.open(sim_store)
    assert pipe.vlm.layers[0] == 0
    a, b = st.read("vlm/enc", slice(0, 8)), ref.read("vlm/enc", slice(0, 8))  # [8, L, S, Dc]
    assert np.array_equal(a[:, 0], b[:, 0])
    assert not np.array_equal(a[:, 1], b[:, 1])
    assert np.array_equal(st.read("vjepa/past", slice(0, 8)), ref.read("vjepa/past", slice(0, 8)))
    assert st.attrs["build"]["pipeline"]["vlm"]["deepstack"] is False


def test_overwrite_never_deletes_a_folder_that_is_not_a_store(sim_root, tmp_path, cache_cli):
    """--store pointed at the dataset root itself (or any folder of the user's): refused with one line,
    with or without --overwrite, and every file is still there, byte for byte."""
    root = tmp_path / "data"
    shutil.copytree(sim_root, root)
    before = {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.is_file()}
    for extra in ([], ["--overwrite"]):
        code, _, err = cache_cli("build", "--dataset", "physion-sim", "--root", root, "--store", root, "--models", "tiny",
                                 "--no-progress", *extra)
        assert code == 2 and "not a thinkjepa store; nothing was changed" in err and len(err.strip().splitlines()) == 1, err
    assert {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.is_file()} == before
