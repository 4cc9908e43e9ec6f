"""`thinkjepa-cache simulate`: a Physion-layout contact dataset from the pybullet engine.

The defaults are SimOptions' (thinkjepa_cache/simulate/options.py), the one place they live."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ..infra.progress import progress_bar
from ..simulate.options import SimOptions
from .app import app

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
    overwrite: bool = typer.Option(False, help="Replace a dataset this command wrote before (its simulate.json); any other non-empty --out is refused."),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
    cue: int = typer.Option(0, help="Instead of physics, N trials of the cue dataset: the label is drawn only on "
                                    "frames the VLM samples and no V-JEPA window covers (physion-sim's sampling; "
                                    "docs/train.md, \"Guidance\"). --scenarios and --workers do not apply."),
) -> None:
    """Simulate a Physion-style object-contact dataset (labels from engine contact points)."""
    if cue:
        write_cue(out, cue, frames, size, fps, seed)
        return
    from ..simulate.dataset import simulate_dataset  # imports pybullet, which prints a banner

    opts = SimOptions(scenarios=[s.strip() for s in scenarios.split(",") if s.strip()], per_scenario=per_scenario,
                      frames=frames, fps=fps, size=size, seed=seed)
    total = len(opts.scenarios) * per_scenario
    with progress_bar("simulate", total, not no_progress) as advance:
        n = simulate_dataset(out, opts, workers=workers, overwrite=overwrite, progress=advance)
    typer.echo(f"wrote {n} trials to {out}")


def write_cue(out: Path, trials: int, frames: int, size: int, fps: int, seed: int) -> None:
    """The cue dataset in the Physion layout, with physion-sim's sampling (so `build --dataset physion-sim
    --root OUT` caches it)."""
    from ..infra.errors import UserError
    from ..infra.jsonio import atomic_write
    from ..datasets import resolve_pipeline
    from ..datasets.cue import write_cue_dataset

    if trials < 2:
        raise UserError(f"--cue {trials}: the cue dataset needs at least 2 trials (labels alternate)")
    record = {"cue": trials, "frames": frames, "size": size, "fps": fps, "seed": seed}
    marker = out / "cue.json"
    if marker.is_file() and json.loads(marker.read_text()) == record:  # a rerun of the README's demo
        typer.echo(f"{out} already holds these {trials} cue trials")
        return
    if out.exists() and any(out.iterdir()):
        raise UserError(f"--out {out} is not empty; the cue dataset is written into a new or empty folder")
    try:
        write_cue_dataset(out, resolve_pipeline("physion-sim").sampling, trials=trials, frames=frames, size=size, fps=fps,
                          seed=seed)
    except ValueError as e:  # clips too short for a frame only the VLM sees
        raise UserError(f"--cue: {e}") from None
    atomic_write(marker, json.dumps(record) + "\n")  # last: the dataset is complete
    typer.echo(f"wrote {trials} cue trials to {out}")
