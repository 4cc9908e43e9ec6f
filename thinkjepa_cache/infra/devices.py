"""`--device` for both stages: auto picks CUDA when present; asking for CUDA without it is a UserError."""

from __future__ import annotations

import torch

from .errors import UserError


def pick_device(device: str, index: int = 0) -> torch.device:
    """auto -> cuda:<index mod GPUs> (a DDP process's local rank, a dask worker's number) or cpu;
    anything else as given, checked."""
    if device == "auto":
        return torch.device(f"cuda:{index % torch.cuda.device_count()}" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine (use --device cpu or auto)")
    return torch.device(device)
