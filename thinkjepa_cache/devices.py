"""`--device` for both stages: auto picks CUDA when present; asking for CUDA without it is a UserError."""

from __future__ import annotations

import torch

from .errors import UserError


def pick_device(device: str, local_rank: int = 0) -> torch.device:
    """auto -> cuda:<local_rank> (the DDP process's GPU) or cpu; anything else as given, checked."""
    if device == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine (use --device cpu or auto)")
    return torch.device(device)
