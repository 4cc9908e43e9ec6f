"""Against a real one-node Slurm (slurm-wlm + munge from Debian, started here: slurmctld and slurmd on
127.0.0.1, proctrack/linuxproc, task/none): a `--cluster slurm` build equals the local build bit for
bit, a grid on Slurm workers and as a job array gives the local grid's metrics, `slurm fit` (torchrun,
two gloo processes) equals the same torchrun run launched here, and a job signalled mid-fit
checkpoints, requeues itself and ends with the same weights. Skipped, with the reason, where Slurm
cannot be started (no root, no packages); `.ci/run` installs and runs them."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from thinkjepa_cache.cli import main as cache_main
from thinkjepa_train.cli import main as train_main
from thinkjepa_train.data.synthetic import write_synthetic_store

from conftest import run_main
from storeutil import assert_same, contents
from trainutil import two_row_grid

pytestmark = [pytest.mark.integration, pytest.mark.slurm]
DAEMONS = ("munged", "slurmctld", "slurmd")


def unavailable() -> str | None:
    missing = [c for c in (*DAEMONS, "sbatch", "scontrol") if shutil.which(c) is None and not Path(f"/usr/sbin/{c}").exists()]
    if missing:
        return f"no {', '.join(missing)} (install Debian's slurm-wlm and munge; .ci/run does)"
    if os.geteuid() != 0:
        return "starting slurmctld and slurmd for the tests needs root"
    return None


def sbin(name: str) -> str:
    return shutil.which(name) or f"/usr/sbin/{name}"


def wait_until(check, timeout: float, what: str, every: float = 0.5):
    end = time.time() + timeout
    while time.time() < end:
        got = check()
        if got:
            return got
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    """A one-node Slurm for this module: conf in a temp folder, SLURM_CONF set, stopped at the end."""
    why = unavailable()
    if why:
        pytest.skip(why)
    d = tmp_path_factory.mktemp("slurm")
    host = socket.gethostname().split(".")[0]
    cpus = os.cpu_count() or 2
    for sub in ("spool", "state", "log"):
        (d / sub).mkdir()
    conf = d / "slurm.conf"
    conf.write_text(f"""ClusterName=thinkjepa-test
SlurmctldHost={host}(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
SlurmctldPidFile={d}/slurmctld.pid
SlurmdPidFile={d}/slurmd.pid
SlurmdSpoolDir={d}/spool
StateSaveLocation={d}/state
SlurmctldLogFile={d}/log/slurmctld.log
SlurmdLogFile={d}/log/slurmd.log
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SchedulerParameters=defer_batch
KillWait=5
MinJobAge=5
NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=16000 State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:4
""")
    old = os.environ.get("SLURM_CONF")
    os.environ["SLURM_CONF"] = str(conf)
    started = []
    if subprocess.run(["pgrep", "-x", "munged"], capture_output=True).returncode != 0:
        key = Path("/etc/munge/munge.key")
        if not key.exists():
            key.parent.mkdir(parents=True, exist_ok=True)
            key.write_bytes(os.urandom(1024))
            key.chmod(0o400)
        for p in ("/run/munge", "/var/lib/munge", "/var/log/munge"):
            Path(p).mkdir(parents=True, exist_ok=True)
        subprocess.run([sbin("munged"), "--force"], check=True)
        started.append("munged")
    subprocess.run([sbin("slurmctld"), "-f", str(conf)], check=True)
    subprocess.run([sbin("slurmd"), "-f", str(conf)], check=True)
    wait_until(lambda: "idle" in subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True).stdout,
               60, "the Slurm node to come up idle")
    yield conf
    subprocess.run(["scancel", "--full", "-u", "root"], capture_output=True)
    subprocess.run(["scontrol", "shutdown"], capture_output=True)
    for pidfile in (d / "slurmctld.pid", d / "slurmd.pid"):
        if pidfile.exists():
            pid = int(pidfile.read_text().split()[0])
            wait_until(lambda: not Path(f"/proc/{pid}").exists(), 30, f"pid {pid} to stop")
    if "munged" in started:
        subprocess.run(["pkill", "-x", "munged"])
    if old is None:
        os.environ.pop("SLURM_CONF", None)
    else:
        os.environ["SLURM_CONF"] = old


class _Quiet:
    def readouterr(self):
        return type("Captured", (), {"out": "", "err": ""})()


def cli(main, *args, capsys=None):
    return run_main(main, [str(a) for a in args], capsys or _Quiet())


def queue_empty(job: str | None = None) -> bool:
    args = ["squeue", "-h", *(["-j", job] if job else [])]
    out = subprocess.run(args, capture_output=True, text=True)
    return out.returncode != 0 or not out.stdout.strip()  # a finished job id is unknown to squeue after MinJobAge


JOB = ["--slurm", "cores=1", "--slurm", "memory=1GB", "--slurm", "time=00:20:00", "--slurm", "wait=120"]


def test_a_slurm_build_with_two_worker_jobs_equals_the_local_build(slurm, sim_root, sim_store, tmp_path, capsys):
    store = tmp_path / "slurm.zarr"
    code, out, err = cli(cache_main, "build", "--dataset", "physion-sim", "--root", sim_root, "--store", store,
                         "--cluster", "slurm", *JOB, "--slurm", "jobs=2", "--slurm", f"log_dir={tmp_path / 'logs'}",
                         "--no-progress", capsys=capsys)
    assert code == 0, err + out
    assert "slurm: dask scheduler tcp://" in out and "worker job(s)" in out and "cancelled job(s)" in out
    assert_same(contents(store), contents(sim_store))
    wait_until(queue_empty, 60, "the worker jobs to leave the queue")
    # an error on the cluster (this store was built with another config) still cancels the jobs
    code, out, err = cli(cache_main, "build", "--dataset", "physion-sim", "--root", sim_root, "--store", store,
                         "--no-tokens", "--cluster", "slurm", *JOB, "--slurm", "jobs=2", "--slurm",
                         f"log_dir={tmp_path / 'logs'}", "--no-progress", capsys=capsys)
    assert code == 2 and "was built with a different config" in err and "Traceback" not in err, err
    assert "cancelled job(s)" in out
    wait_until(queue_empty, 60, "the worker jobs to be cancelled after the error")


def test_bad_slurm_options_are_one_line_before_any_work(slurm, sim_root, tmp_path, capsys, monkeypatch):
    store = tmp_path / "never.zarr"
    base = ["build", "--dataset", "physion-sim", "--root", sim_root, "--store", store, "--cluster", "slurm"]
    for extra, needle in ((["--slurm", "partition=nosuch"], "no such partition (this cluster has: debug)"),
                          (["--slurm", "cores=x"], "cores must be int"),
                          (["--slurm", "colour=red"], "expected KEY=VALUE with KEY one of partition"),
                          (["--slurm", "jobs=2", "--scheduler", "tcp://x:1"], "leave out --scheduler")):
        code, _, err = cli(cache_main, *base, *extra, capsys=capsys)
        assert code == 2 and needle in err and "Traceback" not in err, (extra, err)
    start = time.monotonic()  # a worker job Slurm refuses (more memory than the node has): its reason, at once
    code, _, err = cli(cache_main, *base, "--slurm", "memory=100000GB", "--slurm", "wait=600", capsys=capsys)
    assert code == 2 and "Slurm refuses the worker job" in err and ("emory" in err or "node configuration" in err), err
    assert time.monotonic() - start < 60 and len(err.strip().splitlines()) == 1
    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch
    code, _, err = cli(cache_main, *base, capsys=capsys)
    assert code == 2 and "no sbatch on PATH" in err
    assert not store.exists()


GRID = two_row_grid("slurm grid", 2)


def grid_metrics(out: Path) -> dict:
    return {p.parent.parent.name: json.loads(p.read_text())["metrics"] for p in (out / "runs").glob("*/*/result.json")}


def same_metrics(got: dict, want: dict) -> None:
    """Equal to float noise: a Slurm job runs torch on its one CPU, this process on more (summation order)."""
    assert got.keys() == want.keys()
    for row in want:
        assert got[row].keys() == want[row].keys()
        for m, v in want[row].items():
            assert got[row][m] == pytest.approx(v, abs=1e-4), (row, m)


def test_a_grid_on_slurm_workers_and_as_a_job_array_gives_the_local_metrics(slurm, tmp_path, capsys):
    store = write_synthetic_store(tmp_path / "syn.zarr", n=32)
    (tmp_path / "g.toml").write_text(GRID)
    local = tmp_path / "local"
    code, _, err = cli(train_main, "grid", "run", tmp_path / "g.toml", "--store", store, "--out", local, "--device", "cpu",
                       capsys=capsys)
    assert code == 0, err
    on_dask = tmp_path / "dask"
    code, out, err = cli(train_main, "grid", "run", tmp_path / "g.toml", "--store", store, "--out", on_dask, "--device",
                         "cpu", "--cluster", "slurm", *JOB, "--slurm", "jobs=2", capsys=capsys)
    assert code == 0, err + out
    assert "2/2 cells finished" in out
    want = grid_metrics(local)
    assert set(want) == {"film", "none"}
    same_metrics(grid_metrics(on_dask), want)
    array = tmp_path / "array"
    code, out, err = cli(train_main, "slurm", "grid", tmp_path / "g.toml", "--store", store, "--out", array, "--device",
                         "cpu", *JOB, capsys=capsys)
    assert code == 0, err + out
    job = out.split("submitted array job ")[1].split()[0]
    wait_until(lambda: queue_empty(job), 300, f"array job {job}")
    same_metrics(grid_metrics(array), want)
    wait_until(queue_empty, 60, "the queue to empty")


FIT = ["--epochs", 12, "--dim", 32, "--depth", 2, "--heads", 2, "--batch-size", 2, "--log-every", 1, "--device", "cpu"]


@pytest.fixture(scope="module")
def fit_store(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("fit") / "syn.zarr", n=48)


@pytest.fixture(scope="module")
def local_torchrun(fit_store, tmp_path_factory):
    """The same 2-process gloo fit launched here with torchrun: the reference weights."""
    run = tmp_path_factory.mktemp("local") / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           "-m", "thinkjepa_train", "fit", "--store", str(fit_store), "--out", str(run), "--no-progress",
                           *map(str, FIT)], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run


def submit_fit(run: Path, store, capsys) -> str:
    code, out, err = cli(train_main, "slurm", "fit", *JOB, "--slurm", "cores=2", "--slurm", "procs_per_node=2",
                         "--slurm", "env=export OMP_NUM_THREADS=1", "--store", store, "--out", run, *FIT, capsys=capsys)
    assert code == 0, err + out
    return out.split("submitted job ")[1].split(":")[0]


def same_weights(a: Path, b: Path) -> None:
    wa, wb = load_file(str(a / "last.safetensors")), load_file(str(b / "last.safetensors"))
    assert set(wa) == set(wb)
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k], err_msg=k)


def test_slurm_fit_runs_torchrun_and_equals_the_local_torchrun_run(slurm, fit_store, local_torchrun, tmp_path, capsys):
    run = tmp_path / "run"
    job = submit_fit(run, fit_store, capsys)
    wait_until(lambda: queue_empty(job), 600, f"job {job}")
    log = (run / f"slurm-{job}.out").read_text()
    assert json.loads((run / "last.json").read_text())["world_size"] == 2, log[-3000:]
    assert "rendezvous" in log
    same_weights(run, local_torchrun)
    assert json.loads((run / "last.json").read_text())["metrics"] == json.loads((local_torchrun / "last.json").read_text())["metrics"]


def test_a_job_signalled_mid_fit_checkpoints_requeues_and_ends_with_the_same_weights(slurm, fit_store, local_torchrun,
                                                                                      tmp_path, capsys):
    run = tmp_path / "run"
    job = submit_fit(run, fit_store, capsys)
    metrics = run / "metrics.jsonl"
    wait_until(lambda: metrics.exists() and len(metrics.read_text().splitlines()) >= 5, 300, "training to start")
    subprocess.run(["scancel", "--signal=USR1", "--batch", job], check=True)
    wait_until(lambda: "checkpointed; requeueing" in (run / f"slurm-{job}.out").read_text(), 300, "the checkpoint")
    wait_until(lambda: "restart 1" in (run / f"slurm-{job}.out").read_text(), 300, "the requeued job to start")
    wait_until(lambda: queue_empty(job), 600, f"job {job} to finish")
    log = (run / f"slurm-{job}.out").read_text()
    stopped_at = int(log.split("checkpointed at step ")[1].split(";")[0])
    assert f"resumed at step {stopped_at} " in log.split("restart 1")[1], log[-3000:]  # the requeued job went on from there
    total = json.loads((local_torchrun / "last.json").read_text())["step"]
    assert 0 < stopped_at < total  # it stopped mid-run, then went on
    same_weights(run, local_torchrun)
