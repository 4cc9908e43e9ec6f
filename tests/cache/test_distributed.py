"""Scale-out: a dask shard task's work in-process; two-process gloo DDP trains and its checkpoint loads.
(Two dask workers building what one process builds, resuming across both: tests/cache/test_ecosystem.py, on S3.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from storeutil import assert_same, contents
from thinkjepa_cache.store import Store

pytestmark = pytest.mark.integration


def assert_same_arrays(a, b):
    assert_same(contents(a), contents(b))


def test_a_shard_task_trusts_the_check_made_once_and_reads_only_its_shard(sim_root, sim_store, pipe, tiny_models,
                                                                           tmp_path, monkeypatch):
    """The work of one dask shard task, in-process: it gets only its shard's manifest rows (any other
    row would be a KeyError), neither re-fingerprints the manifest nor reads every marker, builds the
    arrays a single-process build builds, and skips its shard once committed (a task dask reruns)."""
    from conftest import sim_rows
    from thinkjepa_cache.build import builder as build
    from thinkjepa_cache.build.builder import run_build
    from thinkjepa_cache.build.distributed import build_one_shard

    rows = sim_rows(sim_root, pipe)
    path = tmp_path / "part.zarr"
    run_build(pipe, rows, sim_root, path, tiny_models, limit=8, decode_workers=0)  # shard 0 committed; creates the store

    def whole_manifest_work(*a, **k):
        raise AssertionError("a shard task redid the up-front check")

    monkeypatch.setattr(build, "build_config", whole_manifest_work)
    monkeypatch.setattr(Store, "done_mask", whole_manifest_work)
    monkeypatch.setattr(Store, "failures", whole_manifest_work)
    fences = []
    mine = {i: rows[i] for i in range(8, 16)}
    assert build_one_shard(pipe, mine, str(sim_root), str(path), 1, False, tiny_models, lambda: fences.append(1)) == 8
    assert fences == [1]  # the lease fence, once, before the shard's commit
    assert build_one_shard(pipe, mine, str(sim_root), str(path), 1, False, tiny_models, lambda: fences.append(1)) == 0
    monkeypatch.undo()
    built, whole = contents(path), contents(sim_store)
    for name in ("vjepa/past", "vlm/enc_mean", "targets/contact"):
        np.testing.assert_array_equal(built[name][8:16], whole[name][8:16])
    assert Store.open(path).done_mask().tolist() == [True] * 16 + [False] * 8


def test_two_process_gloo_ddp_trains_and_its_checkpoint_loads(tmp_path):
    from thinkjepa_train.data.synthetic import write_synthetic_store

    store = write_synthetic_store(tmp_path / "syn.zarr")
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           "-m", "thinkjepa_train", "fit", "--store", str(store), "--epochs", "2", "--dim", "32",
                           "--depth", "2", "--heads", "2", "--out", str(run), "--no-progress"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    meta = json.loads((run / "last.json").read_text())
    assert meta["world_size"] == 2 and meta["step"] == 2 * 3  # 38 train samples: 19 per rank, 3 batches of 8
    from thinkjepa_train.training.evaluate import evaluate
    from trainutil import opened

    model, data, cfg = opened(run, "last")
    again = evaluate(model, data, cfg.eval_split, torch.device("cpu"), cfg).row()  # the checkpoint is the model rank 0 scored
    for k in ("loss", "latent_fd", "acc", "auc"):
        assert again[k] == pytest.approx(meta["metrics"][k], rel=1e-5), k
