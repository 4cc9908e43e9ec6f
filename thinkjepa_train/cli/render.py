"""`render`: a run's predictions drawn on the samples' own frames, an mp4 and a GIF per sample."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import app
from .run_options import Checkpoint, Device, RunDir, Split, Store, Trackers


def sample_list(spec: str) -> list[int]:
    from thinkjepa_cache.infra.errors import UserError

    try:
        return [int(k) for k in spec.split(",") if k.strip()]
    except ValueError:
        raise UserError(f"--samples must be a comma list of store indices, got {spec!r}") from None


@app.command()
def render(
    run: RunDir, split: Split = "test",
    out: Path = typer.Option(..., help="Folder for the mp4s, GIFs and render.json (the index of what was drawn)."),
    samples: Optional[str] = typer.Option(None, help="Store indices, comma separated (as `inspect --sample` and predict's `index`)."),
    worst: Optional[int] = typer.Option(None, help="The split's N samples with the largest error by the task's metric (default 3)."),
    best: Optional[int] = typer.Option(None, help="The split's N samples with the smallest error."),
    root: Optional[Path] = typer.Option(None, help="The dataset folder the store was built from (default: its pipeline's)."),
    manifest: Optional[Path] = typer.Option(None, help="The manifest the store was built from (default ROOT/manifest.parquet)."),
    width: int = typer.Option(480, help="Width in pixels of one panel (even)."),
    fps: Optional[float] = typer.Option(None, help="Frame rate of the videos (default: the source's)."),
    gif: bool = typer.Option(True, help="Also a GIF of each sample (for docs and trackers)."),
    camera: str = typer.Option("arkit", help="Camera axes of the trajectories: arkit (EgoDex: y up, looking down -z) | opencv."),
    checkpoint: Checkpoint = None, store: Store = None, device: Device = "auto", trackers: Trackers = True,
) -> None:
    """Per sample: the observed and future frames with, for trajectories, the true (green) and predicted
    (magenta) joints projected in each frame's camera; for contact, label, probability and VLM text;
    for rollout, the true and predicted latents as PCA-to-RGB images (docs/train.md#seeing-predictions)."""
    from thinkjepa_cache.infra.errors import UserError

    from ..run.trained import Run

    if sum(x is not None for x in (samples, worst, best)) > 1:
        raise UserError("pass one of --samples, --worst and --best")
    for name, n in (("--worst", worst), ("--best", best)):
        if n is not None and n < 1:
            raise UserError(f"{name} must be at least 1, got {n}")
    if width < 16 or width % 2:
        raise UserError(f"--width must be an even number of pixels >= 16, got {width}")
    chosen = sample_list(samples) if samples is not None else None
    if chosen is None and best is None and worst is None:
        worst = 3
    from ..training import tracking

    written = Run.open(run, checkpoint, store, device).render(split, out, chosen, worst, best, root, manifest, width, fps,
                                                               gif, camera, echo=typer.echo)
    with tracking.follow(run, trackers) as mirror:
        mirror.media([out / (w.get("gif") or w["mp4"]) for w in written], f"render-{split}", tracking.last_step(run))
    typer.echo(f"wrote {out / 'render.json'}")
