"""thinkjepa stage one: sample clips, run frozen V-JEPA 2 and Qwen3-VL once, cache features in Zarr."""

__version__ = "0.1.0"
