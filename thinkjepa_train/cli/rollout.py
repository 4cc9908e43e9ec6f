"""`rollout`: recursive rollout of a trained run at several horizons (paper Eqs. 3-4)."""

from __future__ import annotations

import typer

from thinkjepa_cache.infra.errors import UserError

from ..training import tracking
from ..viz.plots import rollout_plot
from .app import app
from .run_options import Checkpoint, Device, RunDir, Split, Store, Trackers


@app.command()
def rollout(
    run: RunDir, split: Split = "test",
    horizons: str = typer.Option("4,8,16,32", help="Horizons in dense frames."),
    start: str = typer.Option("boundary", help="boundary: the context is the last observed steps | clip: the clip's "
                                               "first steps, everything after them predicted (release v1's rollout)."),
    checkpoint: Checkpoint = None, store: Store = None, device: Device = "auto", trackers: Trackers = True,
) -> None:
    """A@H, F@H, Acc@H (trajectory tasks) and latent FD/SL1/CD@H, the per-step and stability curves
    -> rollout-<split>.json and rollout-<split>.png."""
    from ..run.trained import Run
    from ..training.evaluate import diagnostics_line

    try:
        hs = sorted({int(h) for h in horizons.split(",")})
    except ValueError:
        raise UserError(f"--horizons must be a comma list of frame counts, got {horizons!r}") from None
    if start not in ("boundary", "clip"):
        raise UserError(f"--start must be boundary or clip, got {start!r}")
    opened = Run.open(run, checkpoint, store, device)
    result = opened.rollout(split, hs, start)
    name = f"rollout-{split}.json" if start == "boundary" else f"rollout-{split}-{start}.json"
    opened.record(name, result)
    png = rollout_plot(run, split, result["curves"], name.removesuffix(".json"))
    with tracking.follow(run, trackers) as mirror:
        step = tracking.last_step(run)
        mirror.log({f"{name.removesuffix('.json')}/{k}@{h}": v for h, row in result["horizons"].items()
                    for k, v in row.items() if isinstance(v, float)}, step)
        mirror.media([png], "rollout", step)
    for h, row in result["horizons"].items():
        typer.echo(f"H={h:>3}  " + ("  ".join(f"{k} {v:.4f}" for k, v in row.items()) if "skipped" not in row
                                     else f"skipped: {row['skipped']}"))
    if "actions" in result:
        typer.echo(diagnostics_line(result["actions"]))
    typer.echo(f"wrote {run / name}")
