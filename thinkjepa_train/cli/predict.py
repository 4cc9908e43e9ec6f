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
    """One row per sample with its sample_id and the task's columns: prob and label (contact), pred/true
    trajectories (flattened; the shape in the schema metadata), per-sample latent FD (rollout)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ..loop import evaluate

    model, data, cfg, dev = open_run(run, checkpoint, store, device)
    arrays = evaluate(model, data, split, dev, cfg, keep=True).arrays
    idx = arrays["index"]
    own, metadata = data.task.prediction_columns(arrays)
    table = pa.table({"sample_id": data.sample_id[idx].tolist(), "index": idx.tolist(), **own})
    if metadata:
        table = table.replace_schema_metadata(metadata)
    path = out or run / f"predictions-{split}.parquet"
    pq.write_table(table, path)
    typer.echo(f"wrote {len(idx)} predictions to {path}")
