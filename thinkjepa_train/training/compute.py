"""Where the model runs: seeding, moving a batch to the device, and the run's precision and autocast."""

from __future__ import annotations

import functools
import random
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

from thinkjepa_cache.infra.errors import UserError

from ..config.settings import TrainConfig


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def to_device(batch: dict, device: torch.device) -> dict:
    """Copy a (pinned, on CUDA) batch to the device; bf16 (and fp16: an imported release cache) latents
    become float32 there, not on the host."""
    moved = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    return {k: v.float() if v.dtype in (torch.bfloat16, torch.float16) else v for k, v in moved.items()}


BF16_MIN_WIDTH = 256  # on CPU, bf16 autocast pays from this predictor width (docs/benchmarks.md)


@functools.lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """Whether this CPU computes bf16 natively (AMX or AVX512-BF16; Linux's /proc/cpuinfo flags)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


def precision(cfg: TrainConfig, device: torch.device, width: int | None = None) -> str:
    """The run's precision. auto: bf16 autocast on CUDA; on CPU bf16 for predictors at least
    BF16_MIN_WIDTH wide on a CPU with native bf16 (measured 1.45x at width 256 and 1.52x at the paper's
    384, but 0.96-1.15x at 128 and 0.47x at the tiny stores' 64), float32 otherwise. fp16 needs CUDA."""
    p = cfg.precision
    if p == "auto":
        wide = width is not None and width >= BF16_MIN_WIDTH
        p = "bf16" if device.type == "cuda" or (wide and cpu_has_bf16()) else "fp32"
    if p == "fp16" and device.type != "cuda":
        raise UserError("--precision fp16 needs a CUDA device (use bf16 or fp32 on CPU)")
    return p


def autocast(device: torch.device, cfg: TrainConfig | None = None):
    """The forward's autocast context for the run's precision (a fit resolves auto before training; no
    config: the device's default)."""
    p = precision(cfg, device) if cfg is not None else ("bf16" if device.type == "cuda" else "fp32")
    if p == "fp32":
        return nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16 if p == "bf16" else torch.float16)
