"""`predict`: per-sample predictions of a trained run (contact probabilities or trajectories) to Parquet."""

from __future__ import annotations

from pathlib import Path

import typer

from . import app
from .run_options import Checkpoint, Device, Run, Split, Store, open_run


@app.command()
def predict(
    run: Run, split: Split = "test",
    out: Path = typer.Option(None, help="Parquet file (default RUN/predictions-<split>.parquet)."),
    checkpoint: Checkpoint = None, store: Store = None, device: Device = "auto",
) -> None:
    """One row per sample with its sample_id: prob and label (contact) or pred/true trajectories (flattened)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ..loop import evaluate

    model, data, cfg, dev = open_run(run, checkpoint, store, device)
    arrays = evaluate(model, data, split, dev, cfg, keep=True).arrays
    idx = arrays["index"]
    cols = {"sample_id": data.sample_id[idx].tolist(), "index": idx.tolist()}
    if data.task == "contact":
        cols.update(prob=arrays["prob"].tolist(), label=arrays["label"].astype(int).tolist())
    if data.task == "trajectory":
        t, j = arrays["traj_hat"].shape[1:3]
        cols.update(trajectory=arrays["traj_hat"].reshape(len(idx), -1).tolist(),
                    target=arrays["traj"].reshape(len(idx), -1).tolist())
    if data.task == "rollout":
        cols.update(latent_fd=arrays["latent_fd"].tolist())  # per sample: FD averaged over its tokens
    table = pa.table(cols)
    if data.task == "trajectory":
        table = table.replace_schema_metadata({b"trajectory_shape": f"{t},{j},3".encode()})
    path = out or run / f"predictions-{split}.parquet"
    pq.write_table(table, path)
    typer.echo(f"wrote {len(idx)} predictions to {path}")
