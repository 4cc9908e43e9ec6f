"""The store in the ecosystem: readers no one here wrote (xarray, tensorstore), no consolidated metadata,
and stores on object storage through a real S3 API server (moto's server mode on 127.0.0.1)."""

from __future__ import annotations

import json
import sys
import warnings

import numpy as np
import pytest
import zarr

from storeutil import assert_same, contents, sigkill_mid_build
from thinkjepa_cache.store import Store, open_xarray

pytestmark = [pytest.mark.integration, pytest.mark.lowest]  # version-sensitive APIs: CI runs these on the oldest versions too

GROUPS = ("", "vjepa", "vlm", "frames", "meta", "targets")


def test_xarray_opens_every_group_with_the_schema_dimension_names(sim_store):
    import xarray as xr

    st = Store.open(sim_store)
    schema = st.schema()
    seen = set()
    for group in GROUPS:
        ds = xr.open_zarr(str(sim_store), group=group or None, zarr_format=3, consolidated=False, decode_cf=False)
        for var in ds.data_vars:
            name = f"{group}/{var}" if group else var
            seen.add(name)
            if name == "tables":
                continue
            assert ds[var].dims == schema[name].dimension_names, name
            assert np.array_equal(ds[var].values, st.zarr_array(name)[:]), name  # the stored values, as stored
        decoded = open_xarray(sim_store, group)
        for var in decoded.data_vars:
            name = f"{group}/{var}" if group else var
            assert np.array_equal(decoded[var].values, st.read(name, slice(None))), name  # bf16 decoded like ours
    assert seen == set(schema) | {"tables"}  # and the tables node: each sample's shard table
    vlm = open_xarray(sim_store, "vlm")
    assert vlm["layer"].values.tolist() == st.attrs["layers"] and vlm["split"].values.tolist() == st.strings("split").tolist()
    assert float(vlm["enc_mean"].sel(layer=27).isel(sample=0).mean()) == pytest.approx(
        float(st.read("vlm/enc_mean", 0)[-1].mean()))


def test_tensorstore_reads_every_array_bit_for_bit(sim_store):
    ts = pytest.importorskip("tensorstore")

    st = Store.open(sim_store)
    for name in st.array_names():
        arr = ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": str(sim_store / name)}}).result()
        assert np.array_equal(arr.read().result(), st.zarr_array(name)[:]), name
        assert tuple(arr.domain.labels) == st.schema()[name].dimension_names, name


def test_no_consolidated_metadata_and_only_core_dtypes(sim_store):
    root = json.loads((sim_store / "zarr.json").read_text())
    assert root.get("consolidated_metadata") is None  # absent, or null as zarr 3.1.0 writes it
    core = {"bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "float16", "float32", "float64"}
    for meta_file in sim_store.rglob("zarr.json"):
        meta = json.loads(meta_file.read_text())
        if meta["node_type"] == "array":
            assert meta["data_type"] in core, meta_file
    st = Store.open(sim_store)
    assert len(set(st.strings("sample_id"))) == 24 and set(st.strings("split")) <= {"train", "val", "test"}


# ---- object storage -----------------------------------------------------------------------------------
def _build_cmd(sim_root, url, *extra):
    return [sys.executable, "-m", "thinkjepa_cache", "build", "--dataset", "physion-sim", "--root", str(sim_root),
            "--store", url, "--models", "tiny", "--no-progress", *extra]


def test_sigkill_mid_build_to_s3_then_resume_equals_a_local_build(s3, sim_root, sim_store, cache_cli):
    url = s3()
    cmd = _build_cmd(sim_root, url, "--decode-workers", "0")
    sigkill_mid_build(cmd, url)
    partial = int(Store.open(url).done_mask().sum())
    code, out, err = cache_cli(*cmd[3:])  # the rerun, in-process: the same command line
    assert code == 0, err
    assert f"{partial} already done" in out
    assert_same(contents(url), contents(sim_store))


def test_two_dask_workers_build_to_s3_what_one_process_builds_and_resume_across_both(s3, sim_root, sim_store, cache_cli):
    """A one-shard build in this process, the rest on a local dask cluster of two workers, then a rerun:
    nothing lost, nothing built twice, the arrays of one uninterrupted local build."""
    url = s3()
    code, out, err = cache_cli(*_build_cmd(sim_root, url, "--limit", "8")[3:])
    assert code == 0 and "8 samples written" in out, err
    code, out, err = cache_cli(*_build_cmd(sim_root, url, "--workers", "2")[3:])
    assert code == 0, err
    assert "16 samples written, 8 already done" in out
    assert_same(contents(url), contents(sim_store))
    assert Store.open(url).done_mask().all()
    code, out, err = cache_cli(*_build_cmd(sim_root, url)[3:])
    assert code == 0 and "0 samples written, 24 already done" in out  # a repeated run changes nothing


def test_verify_info_inspect_and_fit_read_from_s3_and_verify_catches_a_missing_shard(s3, sim_store, tmp_path, cache_cli):
    import s3fs

    url = s3()
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.put(str(sim_store), url.removeprefix("s3://"), recursive=True)  # a store uploaded as it is (built locally)
    code, out, err = cache_cli("verify", url)
    assert code == 0 and "24 committed samples checked, 0 problem(s)" in out, err
    for cmd in ("info", "inspect"):
        code, out, err = cache_cli(cmd, url)
        assert code == 0 and url in out, err
    from conftest import run_captured
    from thinkjepa_train.cli import main as train_main

    code, out, err = run_captured(train_main, ["fit", "--store", url, "--out", tmp_path / "run", "--epochs", "1", "--dim", "32",
                                               "--depth", "2", "--heads", "2", "--no-progress"])
    assert code == 0, err
    assert "reads vjepa/past, vjepa/future" in out and "vlm/enc_mean" in out
    shard = sorted(fs.find(url.removeprefix("s3://") + "/vjepa/past/c"))[1]
    fs.rm(shard)
    code, out, _ = cache_cli("verify", url)
    assert code == 1 and "vjepa/past: shard 1 (samples 8-15) is missing from the store" in out
    code, _, err = cache_cli("info", "s3://" + url.removeprefix("s3://").split("/")[0] + "/nothing.zarr")
    assert code == 2 and "not a thinkjepa store" in err


def test_a_memory_url_store_builds_and_reads(sim_root, pipe, tiny_models, sim_store):
    from conftest import sim_rows
    from thinkjepa_cache.build.builder import run_build

    url = "memory://thinkjepa-test/cache.zarr"
    res = run_build(pipe, sim_rows(sim_root, pipe), sim_root, url, tiny_models, decode_workers=0, limit=8)
    assert res.committed == 8 and Store.open(url).done_mask().sum() == 8
    a, b = contents(url), contents(sim_store)
    assert np.array_equal(a["vjepa/past"][:8], b["vjepa/past"][:8]) and a.keys() == b.keys()
    zarr.open_group(url, mode="r", zarr_format=3, use_consolidated=False)


def test_a_process_store_builds_reads_and_is_freed(sim_root, pipe, tiny_models, sim_store, cache_cli):
    """process://: held in this process (zarr's MemoryStore), the same arrays; deleted, it is gone; never
    written, it is no store."""
    import fsspec
    from conftest import sim_rows
    from thinkjepa_cache.build.builder import run_build
    from thinkjepa_cache.store import delete, exists

    url = "process://thinkjepa-test/in-process.zarr"
    res = run_build(pipe, sim_rows(sim_root, pipe), sim_root, url, tiny_models, decode_workers=0, limit=8)
    assert res.committed == 8 and Store.open(url).done_mask().sum() == 8
    a, b = contents(url), contents(sim_store)
    assert np.array_equal(a["vjepa/past"][:8], b["vjepa/past"][:8]) and a.keys() == b.keys()
    assert not fsspec.filesystem("memory").exists("/thinkjepa-test/in-process.zarr")  # not fsspec's memory://
    delete(url)
    assert not exists(url)
    code, _, err = cache_cli("info", "process://nothing.zarr")
    assert code == 2 and "not a thinkjepa store" in err


def _walk_quietly(path) -> dict:
    """A full zarr-python traversal with every warning an error; returns the members by path."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g = zarr.open_group(str(path), mode="r")
        members = dict(g.members(max_depth=None))
        g.tree()
    return members


def test_zarr_python_walks_a_store_without_warnings_and_pandas_reads_its_tables(sim_store, tmp_path, cache_cli):
    import shutil

    import pandas as pd

    members = _walk_quietly(sim_store)
    st = Store.open(sim_store)
    assert {n for n, m in members.items() if isinstance(m, zarr.Array)} == set(st.schema()) | {"tables"}
    assert members["tables"][:].tolist() == (np.arange(st.num_samples) // st.shard_samples).tolist()  # each sample's shard table
    samples = pd.read_parquet(sim_store / "tables" / "samples.parquet")
    assert samples["sample_id"].tolist() == st.strings("sample_id").tolist()
    text = pd.read_parquet(sim_store / "tables" / "shards" / "00001.parquet")
    assert text["sample"].tolist() == list(range(8, 16)) and text["text"].tolist() == st.strings("text")[8:16].tolist()
    # a store made before the node was an array (a group there): zarr warns per Parquet file; upgrade fixes it
    old = tmp_path / "old.zarr"
    shutil.copytree(sim_store, old)
    shutil.rmtree(old / "tables" / "c")
    (old / "tables" / "zarr.json").write_text(json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {}}))
    with pytest.warns(UserWarning, match="not recognized as a component of a Zarr hierarchy"):
        list(zarr.open_group(str(old), mode="r").members(max_depth=None))
    code, _, err = cache_cli("upgrade", old, "--no-progress")
    assert code == 0, err
    _walk_quietly(old)
    again = Store.open(old)
    for column in ("sample_id", "split", "source", "text", "failure"):
        assert again.strings(column).tolist() == st.strings(column).tolist(), column
