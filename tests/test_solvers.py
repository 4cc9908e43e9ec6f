"""Each planning solver finds the minimum of a known cost inside the action bounds (docs/planning.md)."""

from __future__ import annotations

import pytest
import torch

from thinkjepa_cache.errors import UserError
from thinkjepa_train.planning.solvers import SOLVERS, SolverOptions, get_solver

pytestmark = pytest.mark.unit
TOLERANCE = 0.05  # max abs distance of the returned sequence from the true minimiser


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_each_solver_finds_a_known_minimum(name):
    target = torch.tensor([[0.5, -0.3], [0.1, 0.8], [-0.6, 0.0], [0.9, -0.9]])  # [H, A], inside [-1, 1]
    low, high = -torch.ones(2), torch.ones(2)

    def cost(a):  # [N, H, A] -> [N]: a smooth bowl with its minimum at target
        return ((a - target) ** 2).sum((1, 2))

    opts = SolverOptions(horizon=4, samples=256, iterations=60 if name == "gd" else 12, elites=16, lr=0.1)
    best = get_solver(name, opts).minimise(cost, low, high, torch.Generator().manual_seed(0))
    assert best.shape == (4, 2)
    assert (best - target).abs().max() < TOLERANCE, (name, best)


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_a_minimum_outside_the_bounds_is_met_at_the_bound(name):
    low, high = -torch.ones(1), torch.ones(1)
    opts = SolverOptions(horizon=3, samples=128, iterations=60 if name == "gd" else 10, elites=8, lr=0.2)
    best = get_solver(name, opts).minimise(lambda a: ((a - 3.0) ** 2).sum((1, 2)), low, high,
                                           torch.Generator().manual_seed(1))
    assert (best <= 1.0).all() and (best > 1.0 - TOLERANCE).all(), (name, best)


def test_bad_solver_options_are_one_line():
    with pytest.raises(UserError, match="--solver must be one of cem, mppi, gd, got 'adam'"):
        get_solver("adam", SolverOptions())
    with pytest.raises(UserError, match=r"--elites \(9\) must be <= --samples \(4\)"):
        get_solver("cem", SolverOptions(samples=4, elites=9))
