"""`thinkjepa-cache simulate`: a Physion-layout contact dataset from the pybullet engine.

The defaults are SimOptions' (thinkjepa_cache/simulate/options.py), the one place they live."""

from __future__ import annotations

from pathlib import Path

import typer

from ..progress import progress_bar
from ..simulate.options import SimOptions
from . import app

DEFAULT = SimOptions()


@app.command()
def simulate(
    out: Path = typer.Option(..., "--out", help="Folder to write the dataset into (must be empty)."),
    scenarios: str = typer.Option(",".join(DEFAULT.scenarios), help="Comma-separated scenarios."),
    per_scenario: int = typer.Option(DEFAULT.per_scenario, help="Trials per scenario (labels alternate, so classes balance)."),
    frames: int = typer.Option(DEFAULT.frames, help="Frames per video."),
    fps: int = typer.Option(DEFAULT.fps, help="Frames per second (physics runs at 240 Hz)."),
    size: int = typer.Option(DEFAULT.size, help="Video width and height in pixels."),
    seed: int = typer.Option(DEFAULT.seed, help="Seed: the same seed gives the same trials, labels and decoded frames."),
    workers: int = typer.Option(1, help="Parallel worker processes."),
    overwrite: bool = typer.Option(False, help="Replace a non-empty --out."),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
) -> None:
    """Simulate a Physion-style object-contact dataset (labels from engine contact points)."""
    from ..simulate.dataset import simulate_dataset  # imports pybullet, which prints a banner

    opts = SimOptions(scenarios=[s.strip() for s in scenarios.split(",") if s.strip()], per_scenario=per_scenario,
                      frames=frames, fps=fps, size=size, seed=seed)
    total = len(opts.scenarios) * per_scenario
    with progress_bar("simulate", total, not no_progress) as advance:
        n = simulate_dataset(out, opts, workers=workers, overwrite=overwrite, progress=advance)
    typer.echo(f"wrote {n} trials to {out}")
