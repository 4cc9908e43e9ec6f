"""Action-sequence solvers by name (`plan --solver`): each minimises a batched cost over sequences
[N, H, A] inside the action bounds. A new solver is one file here with a class registered below."""

from __future__ import annotations

from typing import Callable

import torch

from thinkjepa_cache.errors import UserError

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


from .cem import CEM  # noqa: E402  (the solvers subclass Solver above)
from .gd import GradientDescent  # noqa: E402
from .mppi import MPPI  # noqa: E402

SOLVERS: dict[str, type[Solver]] = {"cem": CEM, "mppi": MPPI, "gd": GradientDescent}


def get_solver(name: str, opts: SolverOptions) -> Solver:
    if name not in SOLVERS:
        raise UserError(f"--solver must be one of {', '.join(SOLVERS)}, got {name!r}")
    for key in ("horizon", "samples", "iterations", "elites"):
        if getattr(opts, key) < 1:
            raise UserError(f"--{key} must be >= 1, got {getattr(opts, key)}")
    if opts.elites > opts.samples:
        raise UserError(f"--elites ({opts.elites}) must be <= --samples ({opts.samples})")
    return SOLVERS[name](opts)
