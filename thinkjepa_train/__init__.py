"""thinkjepa stage two: train the VLM-guided JEPA predictor and task heads from a stage-one store."""

from thinkjepa_cache import __version__

__all__ = ["__version__"]
