"""The solvers' common base: the interface and the search distribution's start."""

from __future__ import annotations

from typing import Callable

import torch

from ..options import SolverOptions

Cost = Callable[[torch.Tensor], torch.Tensor]  # [N, H, A] -> [N]


class Solver:
    """minimise(cost, low, high, generator, init) -> the best sequence [H, A] found."""

    name = ""

    def __init__(self, opts: SolverOptions):
        self.opts = opts

    def minimise(self, cost: Cost, low: torch.Tensor, high: torch.Tensor, generator: torch.Generator,
                 init: torch.Tensor | None = None) -> torch.Tensor:
        raise NotImplementedError

    def noise(self, shape: tuple[int, int, int], generator: torch.Generator, dtype: torch.dtype) -> torch.Tensor:
        """Standard normal noise [N, H, A], white along the horizon (noise_beta 0) or colored (iCEM,
        Pinneri et al. 2020): power ~ 1/f^beta over the H steps, so beta 2-3 gives smooth sequences, as a
        policy's are, instead of an independent draw per step; each step keeps unit variance."""
        beta = self.opts.noise_beta
        white = torch.randn(shape, generator=generator, dtype=dtype)
        if beta == 0 or shape[1] < 2:
            return white
        n, h, a = shape
        freqs = torch.fft.rfftfreq(h, dtype=dtype)  # [h // 2 + 1]
        scale = torch.ones_like(freqs)
        scale[1:] = freqs[1:] ** (-beta / 2)
        scale[0] = scale[1]  # the mean's power as the lowest frequency's
        spectrum = torch.fft.rfft(white, dim=1) * scale[None, :, None]
        colored = torch.fft.irfft(spectrum, n=h, dim=1)  # [N, H, A]
        return colored / colored.std(dim=(0, 2), keepdim=True).clamp(min=1e-12)

    def start(self, low, high, init):
        """The search distribution's start: mean = init (the last plan shifted) or the box's centre,
        std = half the box's width."""
        h, a = self.opts.horizon, low.shape[0]
        mean = init.clone() if init is not None else ((low + high) / 2).expand(h, a).clone()
        std = ((high - low) / 2).expand(h, a).clone()
        return mean, std

