"""`slurm fit` and `slurm grid` without a cluster: the scripts they write (--dry-run), the run config
they resolve, and their one-line refusals (the real-Slurm runs are tests/test_slurm.py)."""

from __future__ import annotations

import pytest

import json

from thinkjepa_cache.slurm import SlurmSpec
from thinkjepa_train.cli import main as train_main
from thinkjepa_train.synthetic import write_synthetic_store

from conftest import run_main

pytestmark = pytest.mark.integration


def cli(capsys, *args):
    return run_main(train_main, [str(a) for a in args], capsys)


def test_slurm_fit_dry_run_writes_the_torchrun_job_and_the_resolved_config(tmp_path, capsys):
    store = write_synthetic_store(tmp_path / "syn.zarr", n=16)
    cfg = tmp_path / "slurm.toml"
    cfg.write_text('[slurm]\npartition = "gpu"\nnodes = 2\ngpus = 4\nextra = ["--qos=high"]\n'
                   'env = "source /shared/venv/bin/activate"\n')
    run = tmp_path / "run"
    code, out, err = cli(capsys, "slurm", "fit", "--dry-run", "--slurm-config", cfg, "--slurm", "time=02:00:00",
                         "--store", store, "--out", run, "--epochs", 3, "--conditioning", "adaln")
    assert code == 0, err
    assert out == (run / "slurm-fit.sbatch").read_text()
    for line in ("#SBATCH --nodes=2", "#SBATCH --gpus-per-node=4", "#SBATCH --partition=gpu", "#SBATCH --qos=high",
                 "#SBATCH --time=02:00:00", "#SBATCH --requeue", "#SBATCH --signal=B:USR1@120",
                 "source /shared/venv/bin/activate", "--nproc-per-node 4", '--node-rank "$SLURM_NODEID"',
                 f"fit --config {run.resolve() / 'slurm-config.json'}", "--resume", 'scontrol requeue "$SLURM_JOB_ID"'):
        assert line in out, line
    saved = json.loads((run / "slurm-config.json").read_text())["config"]
    assert saved["epochs"] == 3 and saved["conditioning"] == "adaln" and saved["store"] == str(store)


def test_slurm_fit_and_grid_refuse_bad_input_in_one_line(tmp_path, capsys, monkeypatch):
    store = write_synthetic_store(tmp_path / "syn.zarr", n=16)
    for args, needle in ((["--store", store], "slurm fit needs --out RUN"),
                         (["--store", store, "--out", tmp_path / "r", "--conditioning", "filmm"], "--conditioning must be"),
                         (["--slurm", "nodes=0", "--store", store, "--out", tmp_path / "r"], "nodes=0: must be >= 1")):
        code, _, err = cli(capsys, "slurm", "fit", "--dry-run", *args)
        assert code == 2 and needle in err and "Traceback" not in err, (args, err)
    monkeypatch.setenv("PATH", str(tmp_path))  # no Slurm commands
    code, _, err = cli(capsys, "slurm", "fit", "--store", store, "--out", tmp_path / "r")
    assert code == 2 and "no sbatch on PATH" in err
    grid = tmp_path / "g.toml"
    grid.write_text('[grid]\nseeds = [0, 1]\nmetrics = ["acc"]\n[base]\nepochs = 1\n[rows.a]\n[rows.b]\nconditioning = "none"\n')
    code, out, err = cli(capsys, "slurm", "grid", grid, "--store", store, "--out", tmp_path / "g", "--dry-run")
    assert code == 0 and "#SBATCH --array=0-3" in out and '--cell "$SLURM_ARRAY_TASK_ID"' in out, err
    code, _, err = cli(capsys, "grid", "run", grid, "--store", store, "--out", tmp_path / "g", "--cell", 4)
    assert code == 2 and "--cell 4: the grid has cells 0-3" in err


def test_slurm_options_from_a_table_then_flags(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[slurm]\ncores = 2\nextra = ["--qos=a"]\n')
    spec = SlurmSpec.from_options(cfg, ["cores=4", "extra=--constraint=b", "gpus=2"])
    assert (spec.cores, spec.gpus, spec.extra) == (4, 2, ["--qos=a", "--constraint=b"])  # flags over the table
