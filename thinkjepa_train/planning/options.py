"""The solvers' options: the one home of their defaults (`plan`'s flags, `Run.planner`), free of torch so the
CLI can read them at start-up."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SolverOptions:
    horizon: int = 8  # steps of each candidate sequence
    samples: int = 64  # candidates per iteration
    iterations: int = 4
    elites: int = 8  # cem: the best kept to refit the distribution
    temperature: float = 0.05  # mppi: the softmax's temperature over costs
    lr: float = 0.1  # gd: Adam's step size
    momentum: float = 0.25  # cem / mppi: share of the old mean (and std) kept at each refit
