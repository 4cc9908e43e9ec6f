"""`thinkjepa-cache manifest`: walk a dataset folder and write a split manifest."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Optional

import typer

from ..datasets import ADAPTERS, get_adapter, plugins
from ..datasets import resolve_pipeline
from ..datasets.manifest import pipeline_splits, write_manifest
from ..formats.pipeline import check_split_ratios
from ..infra.errors import UserError
from .app import app
from .data_options import Root


@app.command()
def manifest(
    dataset: Optional[str] = typer.Option(None, help="Dataset name (a pipeline in pipelines/ or a plug-in's) or a pipeline .toml."),
    root: Root = None,
    out: Path = typer.Option(None, help="Manifest file (.parquet, .csv, .jsonl); default: <root>/manifest.parquet."),
    train: float = typer.Option(None, help="Train ratio (default from the pipeline)."),
    val: float = typer.Option(None, help="Val ratio."),
    test: float = typer.Option(None, help="Test ratio."),
    seed: int = typer.Option(None, help="Split seed (default from the pipeline)."),
    list_: bool = typer.Option(False, "--list", help="List the dataset adapters and where each comes from, then exit."),
) -> None:
    """Write a manifest with deterministic, seeded train/val/test splits (--list: the adapters)."""
    if list_:
        list_adapters()
        return
    if dataset is None:
        raise UserError("manifest needs --dataset NAME (a pipeline name or .toml; `manifest --list` shows the adapters)")
    pipe = resolve_pipeline(dataset)
    root = Path(root) if root else pipe.default_root()
    if not root.is_dir():
        raise UserError(f"dataset folder {root} not found; pass --root or set {pipe.root_env_var()} ({pipe.dataset.source})")
    adapter = get_adapter(pipe.dataset.adapter)
    adapter.resolve(pipe, root)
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


def list_adapters() -> None:
    """One line per adapter: its name, where it comes from, and its pipeline."""
    from ..formats.pipeline import pipeline_dir

    rows = [(name, f"built-in {cls.__module__}.{cls.__qualname__}", str(Path(str(pipeline_dir())) / f"{name}.toml"))
            for name, cls in sorted(ADAPTERS.items())]
    rows += [(name, f"plug-in {p.origin}", str(p.pipeline)) for name, p in sorted(plugins().items())]
    width = max(len(r[0]) for r in rows)
    for name, origin, pipe in rows:
        typer.echo(f"{name:<{width}}  {origin}  pipeline {pipe}")
