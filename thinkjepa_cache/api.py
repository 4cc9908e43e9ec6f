"""Stage one from Python (docs/python.md): build a store from a dataset or manifest, open one. A thin
layer over what `thinkjepa-cache build` does (the same functions, in-process)."""

from __future__ import annotations

from pathlib import Path

from .build.builder import BuildResult, Models, pick_dtype, run_build
from .datasets import resolve_pipeline
from .datasets.manifest import load_rows
from .encoders.resolve import check_available, resolve_models
from .infra.devices import pick_device
from .store import Store, dask_array, open_xarray


def build_store(dataset: str, store: str, root: str | Path | None = None, manifest: str | Path | None = None,
                models: str | None = None, device: str = "auto", dtype: str = "auto", limit: int | None = None,
                decode_workers: int = 0) -> BuildResult:
    """Build (or resume) `store` for `dataset` (a shipped or plug-in pipeline name, or a .toml) from
    `root` (walked with the pipeline's splits) or `manifest`; models paper | tiny | DIR."""
    pipe = resolve_pipeline(str(dataset))
    choice = resolve_models(pipe, models)
    check_available(choice)
    root, rows = load_rows(pipe, Path(root) if root else None, Path(manifest) if manifest else None)
    dev = pick_device(device)
    loaded = Models(choice, pipe, dev, pick_dtype(dtype, dev))
    return run_build(pipe, rows, root, store, loaded, limit=limit, decode_workers=decode_workers)


def open_store(store: str | Path) -> Store:
    """A store opened for reading (header, arrays, per-sample strings)."""
    return Store.open(str(store))


__all__ = ["BuildResult", "Store", "build_store", "dask_array", "open_store", "open_xarray"]
