"""`thinkjepa-cache merge`: join collections (collect's, plan --record's) into one LeRobot dataset."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import app


@app.command()
def merge(
    sources: list[Path] = typer.Argument(..., help="Collections to join, in order (folders collect or plan --record wrote)."),
    out: Path = typer.Option(..., "--out", help="A new folder for the joined dataset (itself a collection)."),
) -> None:
    """One dataset of the sources' episodes in order, recorded in one env: a DAgger round's data (the
    planner's own episodes beside the data its model learned from)."""
    from ..envs.merge import merge as run

    res = run(out, sources)
    typer.echo(f"{out}: {res['episodes']} episodes, {res['frames']} frames, from {len(sources)} collections")
