"""thinkjepa stage two: train the VLM-guided JEPA predictor and task heads from a stage-one store.

The Python API (docs/python.md): `train`, `load_run` -> `Run` (evaluate, predict, batches), `TrainConfig`,
imported on first use (the CLI imports this package and must not pay for torch before it parses)."""

from thinkjepa_cache.infra.version import __version__

__all__ = ["FitResult", "Run", "TrainConfig", "__version__", "load_run", "train"]


def __getattr__(name: str):
    if name in __all__:
        from . import api  # lazy: brings av, pyarrow, rich, torch, zarr

        return getattr(api, name)
    raise AttributeError(f"module 'thinkjepa_train' has no attribute {name!r}")
