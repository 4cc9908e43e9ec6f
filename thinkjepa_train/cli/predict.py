"""`predict`: per-sample predictions of a trained run (contact probabilities or trajectories) to Parquet."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import app
from .run_options import Checkpoint, Device, RunDir, Split, Store


@app.command()
def predict(
    run: RunDir, split: Split = "test",
    out: Path = typer.Option(None, help="Parquet file (default RUN/predictions-<split>.parquet)."),
    checkpoint: Checkpoint = None, store: Store = None, device: Device = "auto",
    videos: Optional[list[Path]] = typer.Option(None, help="New clips (one folder, or files; repeatable): stage one "
                                                           "runs on them first, with the run's store's protocol and models."),
    models: Optional[str] = typer.Option(None, help="With --videos: paper | tiny | DIR, the models that built the "
                                                    "run's store (checked against its record; default: its pipeline's)."),
) -> None:
    """One row per sample with its sample_id and the task's columns: prob and label (contact), pred/true
    trajectories (flattened; the shape in the schema metadata), per-sample latent FD (rollout)."""
    if videos:
        return predict_videos(run, videos, models, out, checkpoint, device)
    from ..run.trained import Run

    write_predictions(Run.open(run, checkpoint, store, device), split, out or run / f"predictions-{split}.parquet")


def predict_videos(run: Path, videos: list[Path], models: str | None, out: Path | None, checkpoint, device: str) -> None:
    """Stage one on the clips into a temporary store (thinkjepa_cache.build.new_videos), then the run on it."""
    import tempfile

    from thinkjepa_cache.infra.errors import UserError
    from thinkjepa_cache.build.new_videos import build_videos_store

    from ..run.trained import Run

    opened = Run.open(run, checkpoint, device=device)
    data, cfg = opened.data, opened.config
    need = [a for a in data.task.arrays(cfg) + data.task.small_arrays(cfg) if a.startswith("targets/")]
    have = {f"targets/{name}" for name in videos_target_names(data.header)}
    if set(need) - have:
        raise UserError(f"predict --videos: the {data.task.name} task reads {sorted(set(need) - have)}, which new clips "
                        "do not have (annotations); build a store of them with their annotations and predict from it")
    with tempfile.TemporaryDirectory(prefix="thinkjepa-videos-") as tmp:
        loc, n, failed = build_videos_store(data.header, videos, models, device, Path(tmp) / "videos.zarr")
        for i, why in sorted(failed.items()):
            typer.echo(f"  failed clip {i}: {why}", err=True)
        if n == 0:
            raise UserError("predict --videos: no clip could be read (reasons above)")
        on_clips = opened.on_store(loc)
        write_predictions(on_clips, "all", out or run / "predictions-videos.parquet")


def videos_target_names(header) -> list[str]:
    """The targets a store of new clips holds under the run's store's protocol (the videos adapter's)."""
    from dataclasses import replace

    from thinkjepa_cache.datasets import get_adapter

    pipe = header.pipeline
    if pipe is None:
        return []
    return list(get_adapter("videos").target_specs(replace(pipe, dataset=replace(pipe.dataset, targets=[]))))


def write_predictions(run, split: str, path: Path) -> None:
    import pyarrow.parquet as pq

    from thinkjepa_cache.infra.jsonio import atomic_path

    table = run.predictions(split)
    with atomic_path(path) as tmp:  # a reader sees the old table or the new one, never half of one
        pq.write_table(table, tmp)
    typer.echo(f"wrote {table.num_rows} predictions to {path}")
