"""Each planning solver finds the minimum of a known cost inside the action bounds (docs/planning.md)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from thinkjepa_cache.infra.errors import UserError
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


def test_colored_noise_is_smooth_along_the_horizon_with_unit_variance():
    """--noise-beta (iCEM's colored noise): beta 0 is white (successive steps uncorrelated), beta 2.5 smooth
    (successive steps strongly correlated); every step keeps unit variance, and it is seeded."""
    def lag_one(beta):
        noise = get_solver("cem", SolverOptions(horizon=16, noise_beta=beta)).noise((4096, 16, 2), torch.Generator().manual_seed(0),
                                                                                     torch.float32)
        assert noise.shape == (4096, 16, 2)
        assert torch.allclose(noise.std(dim=(0, 2)), torch.ones(16), atol=0.1), beta
        return float(((noise[:, 1:] * noise[:, :-1]).mean() / noise.var()))

    assert abs(lag_one(0.0)) < 0.05
    assert lag_one(2.5) > 0.8
    make = lambda: get_solver("cem", SolverOptions(noise_beta=2.0)).noise((3, 8, 2), torch.Generator().manual_seed(5), torch.float32)  # noqa: E731
    assert torch.equal(make(), make())


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_each_solver_with_colored_noise_still_finds_a_smooth_minimum(name):
    target = torch.linspace(-0.6, 0.6, 6)[:, None].expand(6, 2)  # [H, A]: a slow ramp
    opts = SolverOptions(horizon=6, samples=256, iterations=60 if name == "gd" else 12, elites=16, lr=0.1, noise_beta=2.0)
    best = get_solver(name, opts).minimise(lambda a: ((a - target) ** 2).sum((1, 2)), -torch.ones(2), torch.ones(2),
                                           torch.Generator().manual_seed(0))
    assert (best - target).abs().max() < 2 * TOLERANCE, (name, best)


def test_bad_solver_options_are_one_line():
    with pytest.raises(UserError, match="--noise-beta must be in 0..5"):
        get_solver("cem", SolverOptions(noise_beta=-1.0))
    with pytest.raises(UserError, match="--solver must be one of cem, mppi, gd, got 'adam'"):
        get_solver("adam", SolverOptions())
    with pytest.raises(UserError, match=r"--elites \(9\) must be <= --samples \(4\)"):
        get_solver("cem", SolverOptions(samples=4, elites=9))


def test_each_observed_latent_is_matched_to_the_plan_that_predicted_it():
    from thinkjepa_train.planning.mpc import prediction_error, predicted_for

    # one action per control step, two frames per latent step: the latent seen at control 2 was plan 0's step 0
    assert predicted_for(2, execute=1, frames_per_step=2, steps=3) == (0, 0)
    assert predicted_for(1, execute=1, frames_per_step=2, steps=3) is None  # one frame on: no latent step ends there
    assert predicted_for(1, execute=4, frames_per_step=2, steps=3) == (0, 1)  # four frames on: plan 0's second step
    assert predicted_for(2, execute=3, frames_per_step=2, steps=3) == (0, 2)  # six frames on, 3 from plan 1 do not fit
    assert predicted_for(2, execute=3, frames_per_step=2, steps=2) is None  # beyond what plan 0 predicted
    observed = [np.full((2, 3), float(c)) for c in range(4)]
    trace = [{"observed": o, "predicted": np.stack([o + 1, o + 2])} for o in observed]  # each predicts +1 per step
    # execute 2, f 2: control c's plan step 0 is control c+1's latent, off by exactly 0; a plan one step late: off by 1
    # persistence (the latent seen when the plan was made) is off by 1 each control step
    assert prediction_error(trace, execute=2, frames_per_step=2) == (0.0, 1.0)
    late = [{"observed": o, "predicted": np.stack([o, o + 1])} for o in observed]
    assert prediction_error(late, execute=2, frames_per_step=2) == (1.0, 1.0)
    assert prediction_error([{"observed": observed[0]}], execute=1, frames_per_step=2) is None


def test_the_closed_loop_pair_in_eval_s_fd_is_the_l2_along_d_averaged_over_patches():
    from thinkjepa_train.planning.mpc import fd, l1, prediction_error

    observed = [np.zeros((2, 4)), np.array([[3.0, 4.0, 0, 0], [0, 0, 0, 0]])]  # patch 0 moved by (3, 4): |.| = 5
    trace = [{"observed": observed[0], "predicted": observed[1][None] * 0.5}, {"observed": observed[1]}]
    assert fd(observed[1], observed[0]) == 2.5 and l1(observed[1], observed[0]) == 7 / 8
    # the plan predicted half the move: FD 2.5 / 2 against persistence's 2.5; in L1 7/16 against 7/8
    assert prediction_error(trace, execute=1, frames_per_step=1, metric=fd) == (1.25, 2.5)
    assert prediction_error(trace, execute=1, frames_per_step=1) == (7 / 16, 7 / 8)


def test_a_planning_grid_checks_its_plan_table_before_anything_runs(tmp_path):
    from thinkjepa_train.experiments.grid import load_grid, lower_is_better

    def grid(plan: str, metrics: str = '["success@cem"]') -> Path:
        f = tmp_path / "g.toml"
        f.write_text(f'[grid]\nmetrics = {metrics}\n[base]\n[plan]\n{plan}\n[rows.none]\nconditioning = "none"\n')
        return f

    g = load_grid(grid('solvers = ["cem", "random"]\nepisodes = 2', '["success@cem", "final_distance@random"]'))
    assert g.plan["solvers"] == ["cem", "random"] and g.plan["episodes"] == 2 and g.plan["max_steps"] == 30
    assert not lower_is_better("success@cem") and lower_is_better("final_distance@random")
    for plan, metrics, needle in (
            ('solvers = ["adam"]', '["success@cem"]', "'plan.solvers' must be distinct names of cem, mppi, gd, oracle, random"),
            ('solvers = ["cem", "cem"]', '["success@cem"]', "'plan.solvers' must be distinct"),
            ('episodes = "4"', '["success@cem"]', "'plan.episodes' must be int"),
            ('horizn = 4', '["success@cem"]', "unknown key 'plan.horizn'"),
            ('solvers = ["cem"]', '["success@mppi"]', "metric 'success@mppi': a planning grid reports <m>@<solver>"),
            ('solvers = ["cem"]', '["auc"]', "metric 'auc': a planning grid reports")):
        with pytest.raises(UserError, match=re.escape(needle)):
            load_grid(grid(plan, metrics))


def test_the_cost_over_every_predicted_step_is_the_mean_of_each_steps_distance():
    """--cost l1 scores the last predicted latent; l1-all the mean over every predicted step, so a plan that
    reaches the goal early and stays ranks before one that only ends there."""
    from thinkjepa_train.planning.worlds import COSTS, LatentWorld

    assert COSTS == ["l1", "l2", "l1-all", "l2-all"]
    goal = torch.zeros(4, 3)  # [P, D]
    early = torch.stack([torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(4, 3)])  # at the goal from step 1
    late = torch.stack([torch.ones(4, 3), torch.ones(4, 3), torch.zeros(4, 3)])  # there only at the end
    costs = {}
    for cost in ("l1", "l1-all"):
        world = LatentWorld.__new__(LatentWorld)  # the scoring alone: no run, no encoders
        world.cost_fn, world.every_step, world.goal, world.timings, world.chunk = abs_l1, cost.endswith("-all"), goal, {}, 256
        world.predict = lambda cand: torch.stack([early, late])  # [N, S, P, D]
        costs[cost] = world.cost(torch.zeros(2, 3, 2)).tolist()
    assert costs["l1"] == [0.0, 0.0]
    assert costs["l1-all"] == pytest.approx([0.0, 2 / 3])


def abs_l1(pred, goal):
    return (pred - goal).abs().mean((1, 2))
