"""`slurm fit` and `slurm grid` without a cluster: the scripts they write (--dry-run), the run config
they resolve, and their one-line refusals (the real-Slurm runs are tests/test_slurm.py)."""

from __future__ import annotations

import pytest

import json

from thinkjepa_cache.cluster.slurm import SlurmSpec
from thinkjepa_train.cli import main as train_main
from thinkjepa_train.data.synthetic import write_synthetic_store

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


def test_slurm_fit_script_passes_any_path_to_torchrun_unchanged(tmp_path, capsys):
    """The generated job, run by bash under stub srun / scontrol and a stub Python that records its argv:
    a run folder whose path holds spaces, quotes, `$(...)`, backticks and a `;` reaches torchrun as one
    argument each, exactly (it was once re-parsed inside a single-quoted `bash -c`)."""
    import os
    import stat
    import subprocess

    store = write_synthetic_store(tmp_path / "syn.zarr", n=16)
    stubs = tmp_path / "stubs"
    stubs.mkdir()
    record = tmp_path / "argv.json"
    scripts = {"srun": '#!/bin/bash\nwhile [[ "$1" == --* ]]; do shift; done\nexec "$@"\n',
               "scontrol": "#!/bin/bash\necho node1\n",
               "python": f'#!/usr/bin/env python3\nimport json, sys\nopen({str(record)!r}, "w").write(json.dumps(sys.argv[1:]))\n'}
    for name, text in scripts.items():
        (stubs / name).write_text(text)
        (stubs / name).chmod((stubs / name).stat().st_mode | stat.S_IEXEC)
    run = tmp_path / "my runs" / "it's $(touch PWNED) `id`; a \"b\""
    code, out, err = cli(capsys, "slurm", "fit", "--dry-run", "--slurm", f"python={stubs / 'python'}",
                         "--store", store, "--out", run, "--epochs", 1)
    assert code == 0, err
    env = {**os.environ, "PATH": f"{stubs}:{os.environ['PATH']}", "SLURM_NNODES": "1", "SLURM_NODEID": "0",
           "SLURM_JOB_ID": "7", "SLURM_JOB_NODELIST": "node1"}
    res = subprocess.run(["bash", str(run / "slurm-fit.sbatch")], env=env, cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    argv = json.loads(record.read_text())
    resolved = run.resolve()
    assert argv == ["-m", "torch.distributed.run", "--nproc-per-node", "1", "--nnodes", "1", "--node-rank", "0",
                    "--master-addr", "node1", "--master-port", str(20000 + 7), "-m", "thinkjepa_train", "fit",
                    "--config", str(resolved / "slurm-config.json"), "--out", str(resolved), "--resume", "--no-progress"]
    assert not list(tmp_path.rglob("PWNED"))  # nothing in the path ran
    code, _, err = cli(capsys, "slurm", "fit", "--dry-run", "--store", store, "--out", tmp_path / "a\nb")
    assert code == 2 and "newline" in err and len(err.strip().splitlines()) == 1, err
