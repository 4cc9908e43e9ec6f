"""`thinkjepa-cache build`: run the frozen models over a manifest into a Zarr store (resumable)."""

from __future__ import annotations

import typer

from ..cluster.engine import check_cluster_options
from ..datasets.manifest import load_rows
from ..infra.cluster_options import Cluster, SlurmConfig, SlurmPairs
from ..infra.errors import UserError
from ..infra.progress import progress_bar
from .app import app
from .data_options import Dataset, ExtraRoots, Manifest, Models, Root


@app.command()
def build(
    dataset: Dataset,
    root: Root = None,
    manifest: Manifest = None,
    store: str = typer.Option("cache.zarr", help="Output Zarr store: a path or an fsspec URL (s3://bucket/x.zarr, gs://, memory://)."),
    models: Models = None,
    extra_root: ExtraRoots = None,
    vjepa: str = typer.Option(None, help="Override the V-JEPA 2 checkpoint (hub id or folder)."),
    vlm: str = typer.Option(None, help="Override the Qwen3-VL checkpoint (hub id or folder)."),
    device: str = typer.Option("auto", help="auto | cpu | cuda[:N]."),
    dtype: str = typer.Option("auto", help="Compute dtype: auto (bf16 on GPU, fp32 on CPU) | float32 | bfloat16 | float16."),
    limit: int = typer.Option(None, help="Only the first N samples (rounded up to whole shards); rerun without it to finish."),
    decode_workers: int = typer.Option(None, help="Decode worker processes (0: decode inline; default: the cores the models leave free; not with --workers/--scheduler, whose workers decode inline)."),
    workers: int = typer.Option(None, help="Build on a local dask cluster of N workers (models loaded once per worker)."),
    scheduler: str = typer.Option(None, help="Build on an existing dask cluster at this scheduler address."),
    cluster: Cluster = "local", slurm_config: SlurmConfig = None, slurm: SlurmPairs = None,
    overwrite: bool = typer.Option(False, help="Replace an existing store built with another config."),
    retry_failed: bool = typer.Option(False, help="Retry samples recorded as failed."),
    tokens: bool = typer.Option(None, "--tokens/--no-tokens", help="Keep the VLM token states (default: the pipeline's store.keep_tokens); without them only FiLM/adaLN can train (from the stored means)."),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
) -> None:
    """Cache V-JEPA 2 latents and Qwen3-VL hidden states. Exit 0: all done; 3: some samples failed."""
    from ..datasets import resolve_pipeline

    if limit is not None and limit < 1:  # options first: nothing is simulated or read for a bad one
        raise UserError("--limit must be >= 1")
    spec = check_cluster_options(workers, scheduler, cluster, slurm_config, slurm)
    if (workers is not None or scheduler or spec) and decode_workers:
        raise UserError("--decode-workers is for a single-process build: dask workers decode inline (a worker process "
                        "may not start processes of its own); scale with --workers instead")
    from ..build.builder import Models, pick_dtype, run_build
    from ..infra.devices import pick_device
    from ..encoders.resolve import check_available, resolve_models

    pipe = resolve_pipeline(dataset)
    if tokens is not None:
        pipe.store.keep_tokens = tokens
    choice = resolve_models(pipe, models, vjepa, vlm)
    check_available(choice)  # a missing model stops here, before any data is simulated or read
    root, rows = load_rows(pipe, root, manifest, extra_roots=tuple(extra_root or ()))
    shard = pipe.store.shard_samples
    n = len(rows) if limit is None else min(-(-limit // shard) * shard, len(rows))
    with progress_bar("build", n, not no_progress) as advance:
        if workers or scheduler or spec:
            from ..build.distributed import run_distributed_build

            pick_device(device)  # a bad --device fails here, not on every worker
            res = run_distributed_build(pipe, rows, root, store, choice, device=device, dtype=dtype, workers=workers,
                                        scheduler=scheduler, overwrite=overwrite, retry_failed=retry_failed,
                                        limit=limit, progress=advance, slurm=spec, echo=typer.echo)
        else:
            from ..build.builder import auto_decode_workers

            dev = pick_device(device)
            loaded = Models(choice, pipe, dev, pick_dtype(dtype, dev))
            if decode_workers is None:
                decode_workers = auto_decode_workers(dev)
            res = run_build(pipe, rows, root, store, loaded, overwrite=overwrite, retry_failed=retry_failed,
                            limit=limit, decode_workers=decode_workers, progress=advance)
    typer.echo(f"{store}: {res.committed} samples written, {res.skipped} already done, {len(res.failed)} failed")
    for i, reason in sorted(res.failed.items()):
        typer.echo(f"  failed [{i}] {reason}")
    if res.failed:
        raise typer.Exit(3)
