"""Numbers on disk <-> numbers in memory. Zarr v3 has no bfloat16, so bf16 is stored as its uint16 bits
and the array's `logical_dtype` attribute says so."""

from __future__ import annotations

import numpy as np


def encode(values, logical: str) -> np.ndarray:
    """torch/numpy floats -> the on-disk representation of `logical` (bf16 -> uint16 bits)."""
    import torch

    t = values if isinstance(values, torch.Tensor) else torch.as_tensor(values)
    if logical == "bfloat16":
        return t.detach().to("cpu", torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    return t.detach().to("cpu", getattr(torch, logical)).numpy()


def decode(values: np.ndarray, logical: str) -> np.ndarray:
    """On-disk values -> float32 for bf16 (exact: bf16 is the top half of float32), unchanged otherwise."""
    if logical == "bfloat16":
        return (np.asarray(values, dtype=np.uint16).astype(np.uint32) << 16).view(np.float32)
    return np.asarray(values)


def to_tensor(values: np.ndarray, logical: str):
    """On-disk values -> a torch tensor in the logical dtype; bf16 bits are reinterpreted, not converted."""
    import torch

    if logical == "bfloat16":
        return torch.from_numpy(np.ascontiguousarray(values, dtype=np.uint16).view(np.int16)).view(torch.bfloat16)
    return torch.from_numpy(np.ascontiguousarray(values))
