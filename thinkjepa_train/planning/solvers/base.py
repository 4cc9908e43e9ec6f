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

    def start(self, low, high, init):
        """The search distribution's start: mean = init (the last plan shifted) or the box's centre,
        std = half the box's width."""
        h, a = self.opts.horizon, low.shape[0]
        mean = init.clone() if init is not None else ((low + high) / 2).expand(h, a).clone()
        std = ((high - low) / 2).expand(h, a).clone()
        return mean, std

