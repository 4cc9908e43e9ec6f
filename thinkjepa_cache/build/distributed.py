"""`build --workers N` / `--scheduler ADDRESS`: the build on dask.distributed.

A worker plugin loads the frozen models once per worker (on GPU machines worker k takes GPU
k mod count); each task builds whole shards, so every shard has exactly one writer. The store is
created (or checked against the config) by one task before any shard task starts, under the store's
lease, which the client holds for the whole build (each shard task checks it before its commit). The
client lists the pending shards once; each shard task gets only its own manifest rows and trusts that
check, reading only its own shard's markers (a task dask reruns after a committed shard is skipped), so
a task costs O(shard), not O(manifest). The store may be a URL (s3://...): every worker writes its
shards there directly. Progress counts completed shard tasks.
"""

from __future__ import annotations

from pathlib import Path

from distributed import WorkerPlugin, get_worker

from ..cluster.engine import dask_client
from ..encoders.resolve import ModelChoice
from ..formats.pipeline import Pipeline
from ..infra.devices import pick_device
from ..infra.lease import fence, store_lease, store_lease_folder
from ..store import Store, fingerprint, location
from .builder import (BuildResult, Models, build_shards, check_shard_memory, collected, open_or_create, pending_shards,
                      pick_dtype)

PLUGIN = "thinkjepa-models"


class ModelsPlugin(WorkerPlugin):
    """Holds one worker's loaded models."""

    name = PLUGIN

    def __init__(self, choice: ModelChoice, pipe: Pipeline, device: str, dtype: str):
        self.choice, self.pipe, self.device, self.dtype = choice, pipe, device, dtype
        self.models: Models | None = None

    def setup(self, worker) -> None:
        import torch

        torch.set_num_threads(max(1, int(worker.state.nthreads)))
        dev = pick_device(self.device, worker.name if isinstance(worker.name, int) else 0)  # GPU k mod count
        self.models = Models(self.choice, self.pipe, dev, pick_dtype(self.dtype, dev))


def _models() -> Models:
    return get_worker().plugins[PLUGIN].models


def _create(pipe: Pipeline, rows: list[dict], store_path: str, overwrite: bool, collection: dict | None) -> None:
    check_shard_memory(pipe, _models(), len(rows))
    open_or_create(store_path, pipe, _models(), rows, overwrite, collection)


def build_one_shard(pipe: Pipeline, rows: dict[int, dict], root: str, store_path: str, shard: int, retry_failed: bool,
                    models: Models, commit_check) -> int:
    """One shard task's work: the client checked the store against the build once, so this opens it
    without re-fingerprinting the manifest (`rows` holds this shard's rows only) and reads only this
    shard's markers; a shard committed meanwhile (dask reran the task) is skipped. Decoded inline: a dask
    worker is a daemonic process, which may not start decode processes of its own."""
    store = Store.open(store_path, mode="r+")
    done, failed = store.shard_markers(shard)
    if (done | (failed & ~retry_failed)).all():
        return 0
    return build_shards(store, pipe, rows, Path(root), models, [shard], 0, lambda n=1: None, commit_check)


def _build_shard(pipe: Pipeline, rows: dict[int, dict], root: str, store_path: str, shard: int, retry_failed: bool,
                 lease_number: int) -> int:
    # the client holds the store's lease: the shard commits only while that lease is still current
    return build_one_shard(pipe, rows, root, store_path, shard, retry_failed, _models(),
                           lambda: fence(store_lease_folder(store_path), lease_number, store_path))


def run_distributed_build(pipe: Pipeline, rows: list[dict], root: Path, store_path, choice: ModelChoice, *,
                          device: str = "auto", dtype: str = "auto", workers: int | None = None,
                          scheduler: str | None = None, overwrite: bool = False, retry_failed: bool = False,
                          limit: int | None = None, progress=lambda n=1: None, slurm=None, echo=print) -> BuildResult:
    """Build on a dask cluster: one task per shard, decoded inline by the worker that runs it. `slurm`
    (a SlurmSpec): the workers are Slurm jobs, their logs beside the store's lease folder."""
    from distributed import as_completed

    store_path = location(store_path)
    logs = Path(slurm.log_dir) if slurm is not None and slurm.log_dir else Path("slurm-logs")
    with store_lease(store_path) as lease, dask_client(workers, scheduler, slurm, logs, echo) as client:
        client.register_plugin(ModelsPlugin(choice, pipe, device, dtype))
        client.submit(_create, pipe, rows, store_path, overwrite, collected(root), pure=False).result()  # the one full check
        store = Store.open(store_path)
        todo, skipped = pending_shards(store, rows, limit, retry_failed)
        progress(skipped)
        tag = fingerprint(store_path)
        futures = {client.submit(_build_shard, pipe, {i: rows[i] for i in range(*store.shard_range(sh))}, str(root),
                                 store_path, sh, retry_failed, lease.number, pure=False,
                                 key=f"thinkjepa-shard-{sh}-{tag}"): sh for sh in todo}
        committed = 0
        for fut in as_completed(futures):
            lease.check()
            committed += fut.result()  # a task's exception surfaces here
            lo, hi = store.shard_range(futures[fut])
            progress(hi - lo)
    return BuildResult(store_path, committed, Store.open(store_path).failures(), skipped)
