"""Store v2: one schema for writer, synthetic store and verify; cached guidance means; tokens-free stores;
v1 stores read and upgraded in place (resumably)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import zarr

from conftest import sim_rows
from storeutil import contents, to_v1
from thinkjepa_cache.build.builder import array_specs, run_build
from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.store import Store
from thinkjepa_cache.tools.inspection import verify_store
from thinkjepa_cache.tools.upgrade import upgrade_store
from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.data.samples import StoreData
from thinkjepa_train.data.synthetic import write_synthetic_store

pytestmark = pytest.mark.integration

SMALL = dict(dim=32, depth=2, heads=2, epochs=2, log_every=1000, batch_size=4)


@pytest.mark.lowest
def test_writer_schema_is_the_store_schema_and_verify_agrees(sim_store, pipe, tiny_models, tmp_path):
    st = Store.open(sim_store)
    writer = {sp.name: sp for sp in array_specs(pipe, tiny_models)}
    assert st.schema() == writer  # written into the attributes, read back equal
    assert set(st.array_names()) == set(writer)
    for name, sp in writer.items():
        stored, logical, dims, _ = st.on_disk(name)
        assert st.shape(name) == (24, *sp.shape) and stored == sp.dtype and tuple(dims) == sp.dimension_names
    assert verify_store(sim_store) == ([], 24)
    syn = write_synthetic_store(tmp_path / "syn.zarr", n=16)
    assert verify_store(syn) == ([], 16)  # the synthetic store derives from the same schema


@pytest.mark.parametrize("axis", [0, 1, 2, 3])
def test_verify_rejects_a_wrong_shape_on_any_axis(tmp_path, axis):
    syn = write_synthetic_store(tmp_path / "syn.zarr", n=16)
    g = zarr.open_group(syn, mode="r+", use_consolidated=False)
    old = g["vjepa/past"]
    shape = list(old.shape)
    shape[axis] += 1
    g.create_array("vjepa/past", shape=tuple(shape), dtype=old.dtype, chunks=tuple(shape), overwrite=True,
                   dimension_names=old.metadata.dimension_names, attributes=dict(old.attrs))
    problems, _ = verify_store(syn)
    assert len(problems) == 1 and f"vjepa/past: shape {tuple(shape)}" in problems[0] and f"(axis {axis})" in problems[0]


def test_verify_rejects_a_wrong_dtype_and_an_array_outside_the_schema(tmp_path):
    syn = write_synthetic_store(tmp_path / "syn.zarr", n=16)
    g = zarr.open_group(syn, mode="r+", use_consolidated=False)
    g.create_array("vlm/enc_len", shape=(16,), dtype="int64", chunks=(8,), overwrite=True, dimension_names=["sample"])
    g.create_array("vlm/extra", shape=(16,), dtype="int32", chunks=(8,), dimension_names=["sample"])
    problems, _ = verify_store(syn)
    assert any("vlm/enc_len: dtype int64" in p for p in problems) and any("vlm/extra: not in" in p for p in problems)


def test_cached_means_are_the_masked_means_of_the_stored_tokens(sim_store):
    st = Store.open(sim_store)
    think = st.attrs["special_ids"]["think"]
    from thinkjepa_cache.store import thinking_span

    for i in range(st.num_samples):
        n = {s: int(st.read(f"vlm/{s}_len", i)) for s in ("enc", "ar")}
        spans = thinking_span(st.read("vlm/enc_ids", i), n["enc"], st.read("vlm/ar_ids", i), n["ar"], *think)
        for s, span in zip(("enc", "ar"), spans):
            tokens = st.read(f"vlm/{s}", i)[:, :n[s]]  # [L, n, Dc] bf16-rounded
            scale = np.abs(tokens).mean(axis=(1, 2))[:, None] + 1e-6  # [L, 1]: bf16 keeps ~3 significant digits
            for suffix, keep in (("", np.ones(n[s], bool)), ("_nospan", ~span[:n[s]])):
                want = tokens[:, keep].mean(1) if keep.any() else np.zeros(tokens.shape[::2], np.float32)
                got = st.read(f"vlm/{s}_mean{suffix}", i)
                assert got.dtype == np.float32
                assert (np.abs(got - want) / scale).max() < 1e-2, (i, s, suffix)
    assert not np.array_equal(st.read("vlm/enc_mean", 0), st.read("vlm/enc", 0).mean(1))  # from unrounded states


def test_a_store_without_tokens_trains_film_and_refuses_xattn(sim_root, sim_store, pipe, tiny_models, tmp_path, cache_cli):
    from thinkjepa_train.training.fit import fit

    lean = tmp_path / "lean.zarr"
    code, _, err = cache_cli("build", "--dataset", "physion-sim", "--root", sim_root, "--store", lean, "--models", "tiny",
                             "--no-tokens", "--no-progress", "--decode-workers", "0", "--dtype", "float32")
    assert code == 0, err
    st, full = Store.open(lean), Store.open(sim_store)
    assert not st.has("vlm/enc") and not st.has("vlm/ar") and verify_store(lean) == ([], 24)
    for name in st.array_names():  # the same arrays, bit for bit, less the tokens
        assert np.array_equal(st.zarr_array(name)[:], full.zarr_array(name)[:]), name
    assert sum(st.stored_bytes(n) for n in st.array_names()) < sum(full.stored_bytes(n) for n in full.array_names())
    a = fit(TrainConfig(store=str(lean), **SMALL), tmp_path / "lean", progress=False, echo=lambda *a: None).metrics
    b = fit(TrainConfig(store=str(sim_store), **SMALL), tmp_path / "full", progress=False, echo=lambda *a: None).metrics
    assert a["acc"] == b["acc"] and a["loss"] == pytest.approx(b["loss"], rel=1e-6)  # film reads only the means
    with pytest.raises(UserError, match="built without VLM tokens.*--conditioning xattn.*--tokens"):
        StoreData(TrainConfig(store=str(lean), conditioning="xattn"))
    code, _, err = cache_cli("build", "--dataset", "physion-sim", "--root", sim_root, "--store", lean, "--models", "tiny",
                             "--tokens", "--no-progress", "--decode-workers", "0", "--dtype", "float32")
    assert code == 2 and "keep_tokens" in err and len(err.strip().splitlines()) == 1  # a resume may not change it


@pytest.fixture
def v1_store(sim_store, tmp_path):
    path = tmp_path / "v1.zarr"
    shutil.copytree(sim_store, path)
    to_v1(path)
    return path


@pytest.mark.lowest
def test_v1_stores_read_and_upgrade_to_what_a_v2_build_trains(v1_store, sim_store, tmp_path, cache_cli):
    from thinkjepa_train.training.fit import fit

    st = Store.open(v1_store)
    assert st.version == 1 and not st.has("vlm/enc_mean") and "consolidated_metadata" in json.loads((v1_store / "zarr.json").read_text())
    assert StoreData(TrainConfig(store=str(v1_store))).plan == {"enc": "vlm/enc", "ar": "vlm/ar"}  # v1: tokens
    v1 = fit(TrainConfig(store=str(v1_store), **SMALL), tmp_path / "v1", progress=False, echo=lambda *a: None).metrics
    with pytest.raises(UserError, match="can be read but not written.*thinkjepa-cache upgrade"):
        Store.open(str(v1_store), mode="r+")
    code, out, err = cache_cli("info", v1_store)
    assert code == 0 and "thinkjepa-cache upgrade" in out
    code, out, err = cache_cli("upgrade", v1_store, "--no-progress")
    assert code == 0 and "format v2" in out, err
    st = Store.open(v1_store)
    assert st.version == 2 and verify_store(v1_store) == ([], 24)
    assert not (v1_store / "meta" / "split").exists() and (v1_store / "tables" / "samples.parquet").is_file()
    before, after = contents(sim_store), contents(v1_store)
    assert before.keys() == after.keys()
    for k in before:
        if "_mean" in k:  # from the bf16 tokens here, from the unrounded states in a v2 build
            np.testing.assert_allclose(after[k], before[k], rtol=0, atol=2e-2 * np.abs(before[k]).max())
        else:
            assert np.array_equal(after[k], before[k]), k
    assert StoreData(TrainConfig(store=str(v1_store))).plan == {"enc": "vlm/enc_mean", "ar": "vlm/ar_mean"}
    up = fit(TrainConfig(store=str(v1_store), **SMALL), tmp_path / "up", progress=False, echo=lambda *a: None).metrics
    v2 = fit(TrainConfig(store=str(sim_store), **SMALL), tmp_path / "v2", progress=False, echo=lambda *a: None).metrics
    assert up["acc"] == v1["acc"] and up["loss"] == pytest.approx(v1["loss"], rel=1e-5)  # the same means, cached
    assert up["acc"] == v2["acc"] and up["loss"] == pytest.approx(v2["loss"], rel=1e-2)  # within bf16 rounding
    assert cache_cli("upgrade", v1_store, "--no-progress")[0] == 0  # a second upgrade is a no-op


def test_an_interrupted_upgrade_resumes_at_the_next_shard(v1_store, tmp_path):
    clean = tmp_path / "clean.zarr"
    shutil.copytree(v1_store, clean)
    assert upgrade_store(str(clean)) == 3

    class Stop(Exception):
        pass

    def stop_after_one(n=1):
        raise Stop

    with pytest.raises(Stop):
        upgrade_store(str(v1_store), progress=stop_after_one)
    st = Store.open(v1_store)
    assert st.version == 1 and st.attrs["upgrading"]["shards_done"] == 1  # still a readable v1 store
    StoreData(TrainConfig(store=str(v1_store)))
    assert upgrade_store(str(v1_store)) == 2  # the two shards left
    a, b = contents(v1_store), contents(clean)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_a_build_into_a_half_created_store_recreates_it(sim_root, sim_store, pipe, tiny_models, tmp_path):
    path = tmp_path / "half.zarr"
    g = zarr.open_group(str(path), mode="w", zarr_format=3, attributes={"thinkjepa_creating": True})
    g.create_array("vjepa/past", shape=(3,), dtype="int32")  # what a build killed while creating leaves
    with pytest.raises(UserError, match="killed while creating"):
        Store.open(path)
    res = run_build(pipe, sim_rows(sim_root, pipe), sim_root, path, tiny_models, decode_workers=0)
    assert res.committed == 24
    a, b = contents(path), contents(sim_store)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_a_foreign_folder_is_never_overwritten(sim_root, pipe, tiny_models, tmp_path):
    path = tmp_path / "mine"
    path.mkdir()
    (path / "notes.txt").write_text("not a store")
    with pytest.raises(UserError, match="not a thinkjepa store"):
        run_build(pipe, sim_rows(sim_root, pipe), sim_root, path, tiny_models, decode_workers=0)
    assert (path / "notes.txt").read_text() == "not a store"


def test_latents_reach_the_loader_as_bf16_bits_and_become_float32_on_the_device(tmp_path):
    import torch

    from thinkjepa_train.training.compute import to_device

    syn = write_synthetic_store(tmp_path / "syn.zarr", n=16)
    ds = StoreData(TrainConfig(store=syn)).dataset("train")
    item, st = ds[0], Store.open(syn)
    i = int(ds.indices[0])
    assert item["past"].dtype == torch.bfloat16 and item["enc_mean"].dtype == torch.float32
    assert np.array_equal(item["past"].float().numpy(), st.read("vjepa/past", i))  # the same numbers, exactly
    assert item["past"].untyped_storage().nbytes() == item["past"].numel() * 2  # a copy of the row, not the shard
    moved = to_device({k: v[None] for k, v in item.items()}, torch.device("cpu"))
    assert moved["past"].dtype == torch.float32 and moved["index"].dtype == item["index"].dtype


def test_in_memory_reads_each_shard_once_and_trains_the_same(tmp_path, monkeypatch):
    from thinkjepa_train.training.fit import fit

    syn = write_synthetic_store(tmp_path / "syn.zarr", n=32)
    calls = []
    real = Store.read_tensor
    monkeypatch.setattr(Store, "read_tensor", lambda self, name, lo, hi: calls.append((name, lo)) or real(self, name, lo, hi))
    streamed = fit(TrainConfig(store=syn, **SMALL), tmp_path / "a", progress=False, echo=lambda *a: None).metrics
    streamed_calls = list(calls)
    calls.clear()
    said = []
    held = fit(TrainConfig(store=syn, in_memory=True, **SMALL), tmp_path / "b", progress=False, echo=said.append).metrics
    assert held == streamed  # the same batches, the same model
    assert any("held in memory" in line for line in said)
    for shard_start in (0, 8):  # shards holding training samples only (the val split starts at sample 19)
        assert streamed_calls.count(("vjepa/past", shard_start)) == SMALL["epochs"]  # streamed: once per epoch
        assert calls.count(("vjepa/past", shard_start)) == 1  # held: read once


def test_in_memory_refuses_a_split_that_does_not_fit(tmp_path, monkeypatch):
    import os

    from thinkjepa_train.training.fit import fit

    syn = write_synthetic_store(tmp_path / "syn.zarr", n=16)
    monkeypatch.setattr(os, "sysconf", lambda name: 1 if name == "SC_AVPHYS_PAGES" else 4096)
    with pytest.raises(UserError, match="--in-memory: the training split takes .* GB, more than 80%"):
        fit(TrainConfig(store=syn, in_memory=True, **SMALL), tmp_path / "r", progress=False, echo=lambda *a: None)


def test_a_store_records_the_env_collected_episodes_came_from_and_an_older_store_resumes_without_it(
        sim_root, pipe, tiny_models, tmp_path):
    """build keeps collect.json's env and kwargs in the build config (plan checks them); a resume with other
    ones is refused; a store made before stores recorded them resumes; a damaged collect.json is one line."""
    from thinkjepa_cache.build.builder import collected, open_or_create
    from thinkjepa_cache.formats.lerobot_writer import COLLECTION_FILE

    rows = sim_rows(sim_root, pipe)
    assert collected(sim_root) is None and collected(None) is None  # Physion-style data: no collection
    data = tmp_path / "data"
    data.mkdir()
    (data / COLLECTION_FILE).write_text(json.dumps({"env": "thinkjepa/PushT-v0", "episodes": 3, "env_kwargs": {"frame_skip": 5}}))
    rec = collected(data)
    assert rec == {"env": "thinkjepa/PushT-v0", "env_kwargs": {"frame_skip": 5}}
    open_or_create(str(tmp_path / "a.zarr"), pipe, tiny_models, rows, False, rec)
    assert Store.open(tmp_path / "a.zarr").header.build["collection"] == rec
    with pytest.raises(UserError, match="collection.env_kwargs.frame_skip: store has 5, this build has 1"):
        open_or_create(str(tmp_path / "a.zarr"), pipe, tiny_models, rows, False, {**rec, "env_kwargs": {"frame_skip": 1}})
    open_or_create(str(tmp_path / "old.zarr"), pipe, tiny_models, rows, False, None)  # as before the record
    assert "collection" not in open_or_create(str(tmp_path / "old.zarr"), pipe, tiny_models, rows, False, rec).header.build
    (data / COLLECTION_FILE).write_text("{not json")
    with pytest.raises(UserError, match="collect.json: not the options file `collect` writes"):
        collected(data)
