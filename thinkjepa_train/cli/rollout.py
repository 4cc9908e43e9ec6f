"""`rollout`: recursive rollout of a trained run at several horizons (paper Eqs. 3-4)."""

from __future__ import annotations

from pathlib import Path

import typer

from . import app


@app.command()
def rollout(
    run: Path = typer.Option(..., help="Run folder written by `fit`."),
    split: str = typer.Option("test"),
    horizons: str = typer.Option("4,8,16,32", help="Horizons in dense frames."),
    checkpoint: str = typer.Option(None, help="best | last (default: the run's --select)."),
    store: Path = typer.Option(None, help="Another store of the same layout (e.g. with a longer future)."),
    device: str = typer.Option("auto"),
) -> None:
    """A@H, F@H, Acc@H (trajectory tasks) and latent FD/SL1/CD@H -> rollout-<split>.json."""
    from thinkjepa_cache.devices import pick_device

    from ..loop import load_run, rollout_eval, write_json

    try:
        hs = sorted({int(h) for h in horizons.split(",")})
    except ValueError:
        from thinkjepa_cache.errors import UserError

        raise UserError(f"--horizons must be a comma list of frame counts, got {horizons!r}") from None
    dev = pick_device(device)
    model, data, cfg = load_run(run, checkpoint, dev, str(store) if store else None)
    if model.vlm_head is not None:
        from thinkjepa_cache.errors import UserError

        raise UserError("rollout needs a latent predictor; this run is the vlm-mlp baseline")
    result = rollout_eval(model, data, split, hs, dev, cfg)
    write_json(run / f"rollout-{split}.json", result)
    for h, row in result["horizons"].items():
        typer.echo(f"H={h:>3}  " + ("  ".join(f"{k} {v:.4f}" for k, v in row.items()) if "skipped" not in row
                                     else f"skipped: {row['skipped']}"))
    typer.echo(f"wrote {run / f'rollout-{split}.json'}")
