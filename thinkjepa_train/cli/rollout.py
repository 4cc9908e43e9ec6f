"""`rollout`: recursive rollout of a trained run at several horizons (paper Eqs. 3-4)."""

from __future__ import annotations

import typer

from .app import app
from .run_options import Checkpoint, Device, Run, Split, Store, Trackers, open_run


@app.command()
def rollout(
    run: Run, split: Split = "test",
    horizons: str = typer.Option("4,8,16,32", help="Horizons in dense frames."),
    start: str = typer.Option("boundary", help="boundary: the context is the last observed steps | clip: the clip's "
                                               "first steps, everything after them predicted (release v1's rollout)."),
    checkpoint: Checkpoint = None, store: Store = None, device: Device = "auto", trackers: Trackers = True,
) -> None:
    """A@H, F@H, Acc@H (trajectory tasks) and latent FD/SL1/CD@H, the per-step and stability curves
    -> rollout-<split>.json and rollout-<split>.png."""
    from thinkjepa_cache.infra.errors import UserError

    from ..loop import rollout_eval, write_json
    from .. import tracking
    from ..plots import rollout_plot

    try:
        hs = sorted({int(h) for h in horizons.split(",")})
    except ValueError:
        raise UserError(f"--horizons must be a comma list of frame counts, got {horizons!r}") from None
    if start not in ("boundary", "clip"):
        raise UserError(f"--start must be boundary or clip, got {start!r}")
    model, data, cfg, dev = open_run(run, checkpoint, store, device)
    if model.vlm_head is not None:
        raise UserError("rollout needs a latent predictor; this run is the vlm-mlp baseline")
    result = rollout_eval(model, data, split, hs, dev, cfg, start)
    name = f"rollout-{split}.json" if start == "boundary" else f"rollout-{split}-{start}.json"
    write_json(run / name, result)
    png = rollout_plot(run, split, result["curves"], name.removesuffix(".json"))
    with tracking.follow(run, trackers) as mirror:
        step = tracking.last_step(run)
        mirror.log({f"{name.removesuffix('.json')}/{k}@{h}": v for h, row in result["horizons"].items()
                    for k, v in row.items() if isinstance(v, float)}, step)
        mirror.media([png], "rollout", step)
    for h, row in result["horizons"].items():
        typer.echo(f"H={h:>3}  " + ("  ".join(f"{k} {v:.4f}" for k, v in row.items()) if "skipped" not in row
                                     else f"skipped: {row['skipped']}"))
    typer.echo(f"wrote {run / name}")
