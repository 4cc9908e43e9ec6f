"""`thinkjepa-cache manifest`: walk a dataset folder and write a split manifest."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import typer

from ..datasets import get_adapter
from ..errors import UserError
from ..manifest import pipeline_splits, write_manifest
from ..pipeline import check_split_ratios, resolve_pipeline
from . import app
from .data_options import Dataset, Root


@app.command()
def manifest(
    dataset: Dataset,
    root: Root = None,
    out: Path = typer.Option(None, help="Manifest file (.parquet, .csv, .jsonl); default: <root>/manifest.parquet."),
    train: float = typer.Option(None, help="Train ratio (default from the pipeline)."),
    val: float = typer.Option(None, help="Val ratio."),
    test: float = typer.Option(None, help="Test ratio."),
    seed: int = typer.Option(None, help="Split seed (default from the pipeline)."),
) -> None:
    """Write a manifest with deterministic, seeded train/val/test splits."""
    pipe = resolve_pipeline(dataset)
    root = Path(root) if root else pipe.default_root()
    if not root.is_dir():
        raise UserError(f"dataset folder {root} not found; pass --root or set {pipe.root_env_var()} ({pipe.dataset.source})")
    adapter = get_adapter(pipe.dataset.adapter)
    sp = pipe.split
    ratios = check_split_ratios({"train": sp.train if train is None else train, "val": sp.val if val is None else val,
                                 "test": sp.test if test is None else test})
    rows = pipeline_splits(pipe, adapter, adapter.walk(root), ratios, seed)
    out = Path(out) if out else root / "manifest.parquet"
    write_manifest(rows, out)
    c = Counter(r["split"] for r in rows)
    pos = sum(1 for r in rows if r["label"] == 1)
    typer.echo(f"wrote {len(rows)} samples to {out} (train {c['train']}, val {c['val']}, test {c['test']}; "
               f"label=1: {pos})")
