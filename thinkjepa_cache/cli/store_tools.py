"""`info`, `verify` and `inspect`: look into a store without writing to it; `upgrade`: v1 -> v2 in place."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import app


@app.command()
def info(store: str = typer.Argument(..., help="A thinkjepa Zarr store: a path or an fsspec URL.")) -> None:
    """Samples done and failed, arrays (shape, dtype, bytes on disk, compression ratio), provenance."""
    from ..tools.inspection import store_info

    typer.echo(store_info(store))


@app.command()
def verify(store: str = typer.Argument(..., help="A thinkjepa Zarr store: a path or an fsspec URL."),
           uncommit: bool = typer.Option(False, "--uncommit", help="Clear the commit markers of the shards holding damaged "
                                                                   "samples (unreadable, non-finite, lost), so the next build rebuilds them.")) -> None:
    """Check every committed sample: readable (every chunk's crc32c), finite, shards present, first-axis
    lengths, token lengths and frame indices sane. Exit 0 if all good, 1 otherwise."""
    from ..tools.inspection import uncommit as clear, verify_report

    problems, checked, damaged = verify_report(store)
    for p in problems:
        typer.echo(f"  {p}")
    typer.echo(f"{store}: {checked} committed samples checked, {len(problems)} problem(s)")
    if uncommit and damaged:
        shards = clear(store, damaged)
        typer.echo(f"uncommitted shard(s) {', '.join(map(str, shards))} ({len(damaged)} damaged samples): rerun the "
                   "build to rebuild them")
    if problems:
        raise typer.Exit(1)


@app.command()
def inspect(store: str = typer.Argument(..., help="A thinkjepa Zarr store: a path or an fsspec URL."),
            sample: Optional[int] = typer.Option(None, help="Draw this sample's timeline audit (needs --out)."),
            out: Optional[Path] = typer.Option(None, help="With --sample: the PNG to write."),
            root: Optional[Path] = typer.Option(None, help="With --sample: the dataset folder the store was built from."),
            manifest: Optional[Path] = typer.Option(None, help="With --sample: the manifest it was built from.")) -> None:
    """The store's arrays as Dask arrays, and the lines of Python that open them; with --sample K --out
    audit.png, that sample's frames on its timeline: the V-JEPA past and future, the VLM's frames, the boundary."""
    from ..infra.errors import UserError

    if sample is None:
        if out is not None:
            raise UserError("--out goes with --sample K (the sample to draw)")
        from ..tools.inspection import inspect_text

        typer.echo(inspect_text(store))
        return
    if out is None:
        raise UserError("--sample needs --out PNG")
    from ..tools.audit import audit_picture

    for line in audit_picture(store, sample, out, root, manifest):
        typer.echo(line)
    typer.echo(f"wrote {out}")


@app.command()
def upgrade(store: str = typer.Argument(..., help="A format v1 thinkjepa store (a path or an fsspec URL)."),
            no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar.")) -> None:
    """Upgrade a v1 store to v2 in place: add the cached guidance means (from the stored tokens), move
    per-sample strings to Parquet tables, label dimensions. Resumable: rerun after an interruption."""
    from ..infra.progress import progress_bar
    from ..store import Store
    from ..tools.upgrade import upgrade_store

    with progress_bar("upgrade", Store.open(store).num_shards, not no_progress) as advance:
        done = upgrade_store(store, progress=advance)
    typer.echo(f"{store}: format v2 ({done} shards of means computed by this run)")
