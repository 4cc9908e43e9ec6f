"""The dask engine both stages scale out on: a local cluster of N single-threaded worker processes, or
an existing cluster at a scheduler address. The build runs one task per shard on it, the experiment
grid one task per (row, seed)."""

from __future__ import annotations

from contextlib import contextmanager

from .errors import UserError


def check_cluster_options(workers: int | None, scheduler: str | None) -> None:
    """--workers N (a local cluster) or --scheduler ADDR (an existing one), as both CLIs take them."""
    if workers is not None and workers < 1:
        raise UserError("--workers must be >= 1")
    if workers is not None and scheduler:
        raise UserError("pass --workers (a local cluster) or --scheduler (an existing one), not both")


@contextmanager
def dask_client(workers: int | None, scheduler: str | None):
    """A connected distributed.Client; a local cluster made here is closed on exit."""
    from distributed import Client, LocalCluster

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
