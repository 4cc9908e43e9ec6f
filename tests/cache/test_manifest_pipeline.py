"""Manifests (schema, splits, bad input) and pipeline configs (resolution, strict validation)."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from collections import Counter

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import REPO

from thinkjepa_cache.datasets import available_datasets, resolve_pipeline
from thinkjepa_cache.datasets.manifest import assign_splits, read_manifest, write_manifest
from thinkjepa_cache.formats.pipeline import pipeline_from_dict

pytestmark = pytest.mark.integration


def test_manifest_command_splits_deterministically(cache_cli, sim_root, tmp_path):
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    assert cache_cli("manifest", "--dataset", "physion-sim", "--root", sim_root, "--out", a)[0] == 0
    assert cache_cli("manifest", "--dataset", "physion-sim", "--root", sim_root, "--out", b)[0] == 0
    ra, rb = read_manifest(a, sim_root), read_manifest(b, sim_root)
    assert ra == rb and len(ra) == 24
    splits = Counter(r["split"] for r in ra)
    assert set(splits) == {"train", "val", "test"}
    for split in ("train", "test"):  # stratified: both labels in the big splits
        assert {r["label"] for r in ra if r["split"] == split} == {0, 1}
    code, _, _ = cache_cli("manifest", "--dataset", "physion-sim", "--root", sim_root, "--out", a, "--seed", "7")
    assert read_manifest(a, sim_root) != rb


def test_grouped_split_keeps_groups_whole():
    rows = [{"sample_id": f"{g}/{i}", "split": "train", "video": "v", "group": g, "label": -1}
            for g in "abcdefghij" for i in range(3)]
    out = assign_splits(rows, {"train": 0.8, "val": 0.1, "test": 0.1}, seed=0, by="group")
    by_group = {}
    for r in out:
        by_group.setdefault(r["group"], set()).add(r["split"])
    assert all(len(s) == 1 for s in by_group.values())
    assert Counter(next(iter(s)) for s in by_group.values()) == {"train": 8, "val": 1, "test": 1}


@pytest.mark.lowest
@pytest.mark.parametrize("fmt", ["parquet", "csv", "jsonl"])
def test_manifest_formats_round_trip(tmp_path, fmt):
    (tmp_path / "v.mp4").write_bytes(b"x")
    rows = [{"sample_id": "s0", "split": "train", "video": "v.mp4", "group": "g", "label": 1,
             "annotation": "", "extra": json.dumps({"k": 1})}]
    write_manifest(rows, tmp_path / f"m.{fmt}")
    assert read_manifest(tmp_path / f"m.{fmt}", tmp_path) == rows


def _bad(tmp_path, rows):
    (tmp_path / "v.mp4").write_bytes(b"x")
    path = tmp_path / "bad.parquet"
    pq.write_table(pa.Table.from_pylist(rows), path)
    return path


@pytest.mark.parametrize("rows, needle", [
    ([{"sample_id": "a", "video": "v.mp4"}], "missing required column(s) split"),
    ([{"sample_id": "a", "split": "train", "video": "v.mp4"}, {"sample_id": "a", "split": "test", "video": "v.mp4"}],
     "row 1: duplicate sample_id 'a'"),
    ([{"sample_id": "a", "split": "train", "video": "gone.mp4"}], "row 0 (a): video file 'gone.mp4' does not exist"),
    ([{"sample_id": "a", "split": "holdout", "video": "v.mp4"}], "row 0 (a): unknown split 'holdout'"),
])
def test_bad_manifests_stop_with_one_line(tmp_path, cache_cli, rows, needle):
    path = _bad(tmp_path, rows)
    code, _, err = cache_cli("build", "--dataset", "physion-sim", "--manifest", path, "--root", tmp_path,
                             "--store", tmp_path / "s.zarr")
    assert code == 2, err
    assert needle in err and str(path) in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s.zarr").exists()


def test_unknown_dataset(cache_cli, tmp_path):
    code, _, err = cache_cli("manifest", "--dataset", "nosuch", "--root", tmp_path)
    assert code == 2 and "unknown dataset 'nosuch'" in err and "physion-sim" in err


def test_missing_root_says_where_data_is_expected(cache_cli, tmp_path):
    code, _, err = cache_cli("manifest", "--dataset", "physion", "--root", tmp_path / "nope")
    assert code == 2 and "not found" in err and "THINKJEPA_DATA_PHYSION" in err


def test_shipped_pipelines_validate():
    assert {"physion", "physion-sim"} <= set(available_datasets())
    for name in available_datasets():
        p = resolve_pipeline(name)
        assert p.dataset.name == name


@pytest.mark.parametrize("text, needle", [
    ("[dataset\nname='x'", "not valid TOML"),
    ("[dataset]\nname='x'\ncolour='red'", "unknown key 'dataset.colour'"),
    ("[dataset]\nname='x'\n[sampling]\npast_frames='eight'", "'sampling.past_frames' must be int"),
    ("[dataset]\nname='x'\n[vlm]\nlayers=[0, 'a']", "'vlm.layers' must be"),
    ("[dataset]\nname='x'\n[extras]\na=1", "unknown section [extras]"),
    ("[dataset]\nname='x'\n[sampling]\npast_frames=7", "must be even"),
    ("[dataset]\nname='x'\n[store]\nclevel=12", "'store.clevel' must be 0..9"),
    ("[dataset]\nname='x'\n[vlm]\nframe_size=0", "'vlm.frame_size' must be >= 1, got 0"),
    ("[dataset]\nname='x'\n[vlm]\nframe_size=-64", "'vlm.frame_size' must be >= 1, got -64"),
    ("[dataset]\nname='x'\n[vjepa]\nbatch_size=0", "'vjepa.batch_size' must be >= 1"),
])
def test_bad_pipeline_names_file_and_key(tmp_path, cache_cli, text, needle):
    path = tmp_path / "p.toml"
    path.write_text(text)
    code, _, err = cache_cli("manifest", "--dataset", path, "--root", tmp_path)
    assert code == 2 and needle in err and str(path) in err, err


def test_pipelines_ship_in_the_wheel(tmp_path):

    repo = REPO
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(repo)],
                   check=True, capture_output=True)
    (whl,) = tmp_path.glob("*.whl")
    names = zipfile.ZipFile(whl).namelist()
    for name in available_datasets():
        assert f"thinkjepa_cache/pipelines/{name}.toml" in names
    for grid in (REPO / "pipelines" / "grids").glob("*.toml"):
        assert f"thinkjepa_cache/pipelines/grids/{grid.name}" in names


def test_a_stores_pipeline_record_rebuilds_the_pipeline():
    """What a store records (Pipeline.to_dict) reads back to the same pipeline for every shipped one, and
    the record tells pipelines apart (a changed value changes it)."""
    import dataclasses

    for name in available_datasets():
        p = resolve_pipeline(name)
        again = pipeline_from_dict(p.to_dict())
        assert again.to_dict() == p.to_dict(), name
        changed = dataclasses.replace(p, sampling=dataclasses.replace(p.sampling, past_frames=p.sampling.past_frames + 2))
        assert pipeline_from_dict(changed.to_dict()).to_dict() != p.to_dict(), name
