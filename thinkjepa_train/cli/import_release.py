"""`import-release`: a release checkpoint (ckpt_best.pt / ckpt_latest.pt) as a run folder that eval,
rollout, predict, tabulate and grids accept (docs/release.md)."""

from __future__ import annotations

from pathlib import Path

import typer

from . import app


@app.command("import-release")
def import_release(
    checkpoint: Path = typer.Argument(..., help="The release's ckpt_best.pt or ckpt_latest.pt."),
    out: Path = typer.Option(..., help="Run folder to write (must not hold a run)."),
    store: str = typer.Option(..., help="The store the run evaluates on (its layout: latent, patch and VLM sizes)."),
    profile: str = typer.Option(..., help="release-v1 | release-v2: the trainer version that wrote the checkpoint "
                                          "(their keys are the same)."),
    heads: int = typer.Option(6, help="Predictor heads (not in the weight shapes; the release uses 6)."),
) -> None:
    """Map the release's `predictor` and `cls_model` weights to ours; sizes from the weight shapes."""
    from ..release_checkpoint import import_checkpoint

    import_checkpoint(checkpoint, out, profile, store, heads=heads, echo=typer.echo)
