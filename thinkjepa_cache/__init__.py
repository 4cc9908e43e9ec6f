"""thinkjepa stage one: sample clips, run frozen V-JEPA 2 and Qwen3-VL once, cache features in Zarr.

The Python API (docs/python.md): `build_store`, `open_store`, and the store's readers `open_xarray` and
`dask_array`, imported on first use."""

from .infra.version import __version__

__all__ = ["__version__", "build_store", "dask_array", "open_store", "open_xarray"]


def __getattr__(name: str):
    """The API's names, imported when first used (the CLIs and workers import this package for its
    version only, and must not pay for torch and transformers)."""
    if name in ("build_store", "dask_array", "open_store", "open_xarray"):
        from . import api  # lazy: brings av, pyarrow, torch, zarr

        return getattr(api, name)
    raise AttributeError(f"module 'thinkjepa_cache' has no attribute {name!r}")
