"""The dask engine both stages scale out on: a local cluster of N single-threaded worker processes, an
existing cluster at a scheduler address, or worker jobs on Slurm (slurm.py). The build runs one task
per shard on it, the experiment grid one task per (row, seed)."""

from __future__ import annotations

from contextlib import contextmanager

from ..infra.errors import UserError
from .slurm import SlurmSpec, check_slurm, job_ids, slurm_dask_cluster


def check_cluster_options(workers: int | None, scheduler: str | None, cluster: str = "local",
                          slurm_config=None, slurm=None):
    """--workers N (a local cluster), --scheduler ADDR (an existing one) or --cluster slurm (worker jobs,
    with --slurm-config/--slurm options), as both CLIs take them; returns the checked SlurmSpec or None.
    The Slurm checks (sbatch on PATH, the partition) run here, before any work."""
    if workers is not None and workers < 1:
        raise UserError("--workers must be >= 1")
    if workers is not None and scheduler:
        raise UserError("pass --workers (a local cluster) or --scheduler (an existing one), not both")
    if cluster not in ("local", "slurm"):
        raise UserError(f"--cluster must be local or slurm, got {cluster!r}")
    if cluster == "local":
        if slurm_config is not None or slurm:
            raise UserError("--slurm-config and --slurm go with --cluster slurm")
        return None
    if scheduler:
        raise UserError("--cluster slurm starts its own scheduler; leave out --scheduler")

    spec = SlurmSpec.from_options(slurm_config, slurm)
    check_slurm(spec)
    return spec


@contextmanager
def dask_client(workers: int | None, scheduler: str | None, slurm=None, log_dir=None, echo=print):
    """A connected distributed.Client; a cluster made here (local, or Slurm jobs for a SlurmSpec `slurm`,
    logs in `log_dir`) is closed on exit, its Slurm jobs cancelled."""
    from distributed import Client, LocalCluster

    if slurm is not None:
        from pathlib import Path

        with slurm_dask_cluster(slurm, workers, Path(log_dir or "slurm-logs"), echo) as cluster:
            client = Client(cluster)
            try:
                try:
                    client.wait_for_workers(1, timeout=slurm.wait)
                except TimeoutError:
                    raise UserError(f"--cluster slurm: no worker job started within {slurm.wait} s (jobs "
                                    f"{', '.join(job_ids(cluster)) or 'not yet submitted'}; `squeue` says why)") from None
                echo(f"slurm: worker job(s) {', '.join(job_ids(cluster))} running")
                yield client
            finally:
                client.close()
        return
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers or 1, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(scheduler or cluster)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
