"""Slurm, as researchers' clusters have it: the dask engine on Slurm jobs (dask-jobqueue's SLURMCluster,
for `build`/`grid run --cluster slurm`), and the job options and checks shared with `thinkjepa-train
slurm fit|grid`, which write sbatch scripts of their own.

Job options come from a `[slurm]` table (`--slurm-config FILE`) and `--slurm KEY=VALUE` flags over it;
every one is checked, and sbatch and the partition are checked against the cluster, before any work.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from ..infra.errors import UserError
from ..infra.toml_check import check_table, field_types, read_toml


@dataclass
class SlurmSpec:
    """What each Slurm job asks for, and how it starts Python."""

    partition: str = ""  # default: the cluster's default partition
    account: str = ""
    time: str = "01:00:00"  # the job's wall-clock limit (sbatch --time)
    cores: int = 1  # CPUs per job (one dask worker per job, or per GPU with gpus > 1)
    memory: str = "8GB"  # per job
    gpus: int = 0  # GPUs per job; dask: one worker per GPU; fit: GPUs per node
    jobs: int = 0  # dask worker jobs (0: as many as --workers, default 1)
    nodes: int = 1  # fit: nodes of the one training job
    procs_per_node: int = 0  # fit: torchrun processes per node (0: gpus, or 1 on CPU)
    extra: list[str] = field(default_factory=list)  # more sbatch lines, e.g. "--qos=high" or "--constraint=a100"
    env: str = ""  # a shell line run before Python starts, e.g. "source /shared/venv/bin/activate"
    python: str = ""  # the Python on the nodes (default: this one, which the nodes must see at the same path)
    wait: int = 600  # seconds to wait for the first dask worker job to start
    signal_seconds: int = 120  # fit: checkpoint this long before the time limit (sbatch --signal)
    log_dir: str = ""  # where the jobs' stdout/stderr go (default: the run or output folder)

    @classmethod
    def from_options(cls, config: Path | None, pairs: list[str] | None) -> "SlurmSpec":
        """The [slurm] table of `config`, then each KEY=VALUE over it, checked against the fields' types."""
        types = field_types(cls)
        values: dict = {}
        if config is not None:
            raw = read_toml(Path(config))
            unknown = sorted(set(raw) - {"slurm"})
            if unknown:
                raise UserError(f"{config}: unknown table [{unknown[0]}] (a Slurm config has one table, [slurm])")
            values.update(check_table(raw.get("slurm", {}), types, str(config), "slurm"))
        for pair in pairs or []:
            key, sep, value = pair.partition("=")
            key = key.strip().replace("-", "_")
            if not sep or key not in types:
                raise UserError(f"--slurm {pair!r}: expected KEY=VALUE with KEY one of {', '.join(types)}")
            kind = types[key]
            try:
                values[key] = [*values.get("extra", []), value] if key == "extra" else kind(value)
            except ValueError:
                raise UserError(f"--slurm {pair!r}: {key} must be {kind.__name__}") from None
        spec = cls(**values)
        for name in ("cores", "wait", "nodes"):
            if getattr(spec, name) < 1:
                raise UserError(f"--slurm {name}={getattr(spec, name)}: must be >= 1")
        for name in ("gpus", "jobs", "procs_per_node", "signal_seconds"):
            if getattr(spec, name) < 0:
                raise UserError(f"--slurm {name}={getattr(spec, name)}: must be >= 0")
        return spec

    @property
    def python_exe(self) -> str:
        return self.python or sys.executable


def check_slurm(spec: SlurmSpec, dask: bool = True) -> None:
    """sbatch on PATH, the partition known to the cluster and (for dask workers) dask-jobqueue
    installed, or one line that says what to fix."""
    import importlib.util

    if dask and importlib.util.find_spec("dask_jobqueue") is None:
        raise UserError("--cluster slurm: the dask-jobqueue package is not installed (pip install 'thinkjepa[slurm]')")
    for cmd in ("sbatch", "squeue", "scancel", "sinfo"):
        if shutil.which(cmd) is None:
            raise UserError(f"--cluster slurm: no {cmd} on PATH (run on a Slurm login node, or put Slurm's commands "
                            "on PATH)")
    try:
        out = subprocess.run(["sinfo", "-h", "-o", "%P"], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        raise UserError("--cluster slurm: sinfo did not answer in 60 s (is slurmctld up?)") from None
    if out.returncode != 0:
        raise UserError(f"--cluster slurm: sinfo failed: {(out.stderr or out.stdout).strip().splitlines()[-1:]}")
    partitions = [p.rstrip("*") for p in out.stdout.split()]
    if spec.partition and spec.partition not in partitions:
        raise UserError(f"--slurm partition={spec.partition}: no such partition (this cluster has: {', '.join(partitions)})")


def directives(spec: SlurmSpec) -> list[str]:
    """The sbatch options every job of ours carries."""
    out = [f"--time={spec.time}"]
    if spec.partition:
        out.append(f"--partition={spec.partition}")
    if spec.account:
        out.append(f"--account={spec.account}")
    return out + list(spec.extra)


@contextmanager
def slurm_dask_cluster(spec: SlurmSpec, workers: int | None, log_dir: Path, echo=print):
    """A dask-jobqueue SLURMCluster scaled to the requested worker jobs (`spec` already checked, by
    cluster.check_cluster_options); its jobs are cancelled on exit, also on an error or Ctrl-C."""
    from dask_jobqueue import SLURMCluster

    per_job = max(1, spec.gpus)  # one worker per GPU
    jobs = spec.jobs or -(-(workers or 1) // per_job)
    log_dir.mkdir(parents=True, exist_ok=True)
    extra = [*spec.extra, *([f"--gpus={spec.gpus}"] if spec.gpus else [])]  # time, partition, account: its own options
    cluster = SLURMCluster(
        cores=max(spec.cores, per_job), processes=per_job, memory=spec.memory, queue=spec.partition or None,
        account=spec.account or None, walltime=spec.time, job_extra_directives=extra,
        job_script_prologue=[spec.env] if spec.env else [], python=spec.python_exe, log_directory=str(log_dir),
        worker_extra_args=["--nthreads", "1"], job_name="thinkjepa-dask", scheduler_options={"dashboard_address": ":0"})
    try:
        test_submit(cluster.job_script(), log_dir)  # a job Slurm will refuse stops here, in seconds, with its reason
        cluster.scale(jobs=jobs)
        echo(f"slurm: dask scheduler {cluster.scheduler_address}; {jobs} worker job(s) submitted (logs in {log_dir})")
        yield cluster
    finally:
        ids = job_ids(cluster)
        cluster.close()  # scancels every job it submitted
        if ids:
            echo(f"slurm: cancelled job(s) {', '.join(ids)}")


def test_submit(script: str, folder: Path) -> None:
    """`sbatch --test-only` on the worker job: Slurm validates it (memory, CPUs, GPUs, partition, time
    against the nodes) and submits nothing. A refusal is one line with sbatch's own reason, where waiting
    for workers would only time out."""
    path = folder / "thinkjepa-dask-worker.sbatch"
    path.write_text(script)
    try:
        out = subprocess.run(["sbatch", "--test-only", str(path)], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        raise UserError("--cluster slurm: sbatch --test-only did not answer in 60 s (is slurmctld up?)") from None
    if out.returncode != 0:
        reason = [ln for ln in (out.stderr or out.stdout).strip().splitlines() if ln.strip()][-1:] or ["(no message)"]
        raise UserError(f"--cluster slurm: Slurm refuses the worker job ({reason[0].strip()}); change the --slurm "
                        f"options it names (the job script: {path})")


def job_ids(cluster) -> list[str]:
    """The Slurm job ids of the cluster's worker jobs submitted so far."""
    return [str(j.job_id) for j in list(cluster.workers.values()) if getattr(j, "job_id", None)]
