"""`import-release`: the release's cache bundle (cache/, supervision_hdf5/, manifests/portable_v1/) as a
v2 store that stage two trains on (docs/release.md)."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import app


@app.command("import-release")
def import_release(
    bundle: Path = typer.Argument(..., help="The release's cache folder: cache/, supervision_hdf5/, manifests/portable_v1/."),
    store: str = typer.Option(..., help="Store to write (a path or an fsspec URL); an interrupted import resumes."),
    enc_tokens: int = typer.Option(1280, help="Prefill tokens stored per sample (the release's v2 loader pads to 1280 "
                                              "and refuses longer)."),
    ar_tokens: int = typer.Option(16, help="Generated-token states stored per sample (v2 pads to 16)."),
    shard_samples: int = typer.Option(8, help="Samples per shard."),
    progress: bool = typer.Option(True),
) -> None:
    """Import the bundle after the release's own checks. Exit 0: all imported; 3: some files failed (recorded)."""
    from ..infra.progress import progress_bar
    from ..release.cache import import_release_cache, read_lines, MANIFESTS

    n = sum(len(read_lines(bundle / MANIFESTS / f)) for f in ("train_cache.txt", "test_cache.txt")) if bundle.is_dir() else 0
    with progress_bar("import", n, enabled=progress) as advance:
        committed, skipped, failed = import_release_cache(bundle, store, enc_tokens, ar_tokens, shard_samples=shard_samples,
                                                          progress=advance)
    typer.echo(f"{store}: {committed} samples imported, {skipped} already done, {len(failed)} failed")
    for i, why in sorted(failed.items())[:10]:
        typer.echo(f"  failed sample {i}: {why}", err=True)
    if failed:
        raise typer.Exit(3)
