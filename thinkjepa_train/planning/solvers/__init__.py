"""Action-sequence solvers by name (`plan --solver`): each minimises a batched cost over sequences
[N, H, A] inside the action bounds. A new solver is one file here (a `base.Solver`) registered below."""

from __future__ import annotations

from thinkjepa_cache.infra.errors import UserError

from ..options import SolverOptions
from .base import Cost, Solver
from .cem import CEM
from .gd import GradientDescent
from .mppi import MPPI

__all__ = ["Cost", "Solver", "SOLVERS", "SolverOptions", "get_solver"]
SOLVERS: dict[str, type[Solver]] = {"cem": CEM, "mppi": MPPI, "gd": GradientDescent}


def get_solver(name: str, opts: SolverOptions) -> Solver:
    if name not in SOLVERS:
        raise UserError(f"--solver must be one of {', '.join(SOLVERS)}, got {name!r}")
    for key in ("horizon", "samples", "iterations", "elites"):
        if getattr(opts, key) < 1:
            raise UserError(f"--{key} must be >= 1, got {getattr(opts, key)}")
    if not 0 <= opts.noise_beta <= 5:
        raise UserError(f"--noise-beta must be in 0..5 (0: white noise; iCEM uses 2-3), got {opts.noise_beta}")
    if opts.elites > opts.samples:
        raise UserError(f"--elites ({opts.elites}) must be <= --samples ({opts.samples})")
    return SOLVERS[name](opts)
