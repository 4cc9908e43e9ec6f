"""`build --workers N` / `--scheduler ADDRESS`: the build on dask.distributed.

A worker plugin loads the frozen models once per worker (on GPU machines worker k takes GPU
k mod count); each task builds whole shards, so every shard has exactly one writer. The store is
created (or checked against the config) by one task before any shard task starts, under the store's
lease, which the client holds for the whole build (each shard task checks it before its commit); shard tasks
skip committed shards exactly as a single-process build does, so a rerun resumes. The store may be a
URL (s3://...): every worker writes its shards there directly. Progress counts completed shard tasks.
"""

from __future__ import annotations

from pathlib import Path

from distributed import WorkerPlugin, get_worker

from .build import BuildResult, Models, check_shard_memory, open_or_create, pending_shards, pick_dtype, run_build
from .cluster import dask_client
from .encoders.resolve import ModelChoice
from .lease import fence, store_lease, store_lease_folder
from .pipeline import Pipeline
from .store import Store, fingerprint, location

PLUGIN = "thinkjepa-models"


class ModelsPlugin(WorkerPlugin):
    """Holds one worker's loaded models."""

    name = PLUGIN

    def __init__(self, choice: ModelChoice, pipe: Pipeline, device: str, dtype: str):
        self.choice, self.pipe, self.device, self.dtype = choice, pipe, device, dtype
        self.models: Models | None = None

    def setup(self, worker) -> None:
        import torch

        from .devices import pick_device

        torch.set_num_threads(max(1, int(worker.state.nthreads)))
        dev = pick_device(self.device, worker.name if isinstance(worker.name, int) else 0)  # GPU k mod count
        self.models = Models(self.choice, self.pipe, dev, pick_dtype(self.dtype, dev))


def _models() -> Models:
    return get_worker().plugins[PLUGIN].models


def _create(pipe: Pipeline, rows: list[dict], store_path: str, overwrite: bool) -> None:
    check_shard_memory(pipe, _models())
    open_or_create(store_path, pipe, _models(), rows, overwrite)


def _build_shard(pipe: Pipeline, rows: list[dict], root: str, store_path: str, shard: int, retry_failed: bool,
                 lease_number: int) -> int:
    # decode inline: a dask worker is a daemonic process, which may not start decode processes of its own;
    # the client holds the store's lease, and the shard commits only while that lease is still current
    res = run_build(pipe, rows, Path(root), store_path, _models(), retry_failed=retry_failed, decode_workers=0,
                    shards=[shard], fence=lambda: fence(store_lease_folder(store_path), lease_number, store_path))
    return res.committed


def run_distributed_build(pipe: Pipeline, rows: list[dict], root: Path, store_path, choice: ModelChoice, *,
                          device: str = "auto", dtype: str = "auto", workers: int | None = None,
                          scheduler: str | None = None, overwrite: bool = False, retry_failed: bool = False,
                          limit: int | None = None, progress=lambda n=1: None) -> BuildResult:
    """Build on a dask cluster: one task per shard, decoded inline by the worker that runs it."""
    from distributed import as_completed

    store_path = location(store_path)
    with store_lease(store_path) as lease, dask_client(workers, scheduler) as client:
        client.register_plugin(ModelsPlugin(choice, pipe, device, dtype))
        rows_f = client.scatter(rows, broadcast=True)
        client.submit(_create, pipe, rows_f, store_path, overwrite, pure=False).result()
        store = Store.open(store_path)
        todo, skipped = pending_shards(store, rows, limit, retry_failed)
        progress(skipped)
        tag = fingerprint(store_path)
        futures = {client.submit(_build_shard, pipe, rows_f, str(root), store_path, sh, retry_failed, lease.number,
                                 pure=False, key=f"thinkjepa-shard-{sh}-{tag}"): sh for sh in todo}
        committed = 0
        for fut in as_completed(futures):
            lease.check()
            committed += fut.result()  # a task's exception surfaces here
            lo, hi = store.shard_range(futures[fut])
            progress(hi - lo)
    return BuildResult(store_path, committed, Store.open(store_path).failures(), skipped)
