"""`info`, `verify` and `inspect`: look into a store without writing to it."""

from __future__ import annotations

from pathlib import Path

import typer

from . import app


@app.command()
def info(store: Path = typer.Argument(..., help="A thinkjepa Zarr store.")) -> None:
    """Samples done and failed, arrays (shape, dtype, bytes on disk, compression ratio), provenance."""
    from ..inspection import store_info

    typer.echo(store_info(store))


@app.command()
def verify(store: Path = typer.Argument(..., help="A thinkjepa Zarr store.")) -> None:
    """Check every committed sample: readable, finite, shards present, first-axis lengths, token lengths
    and frame indices sane. Exit 0 if all good, 1 otherwise."""
    from ..inspection import verify_store

    problems, checked = verify_store(store)
    for p in problems:
        typer.echo(f"  {p}")
    typer.echo(f"{store}: {checked} committed samples checked, {len(problems)} problem(s)")
    if problems:
        raise typer.Exit(1)


@app.command()
def inspect(store: Path = typer.Argument(..., help="A thinkjepa Zarr store.")) -> None:
    """The store's arrays as Dask arrays, and the lines of Python that open them."""
    from ..inspection import inspect_text

    typer.echo(inspect_text(store))
