"""The solvers' options: the one home of their defaults (`plan`'s flags, `Run.planner`), free of torch so the
CLI can read them at start-up."""

from __future__ import annotations

from dataclasses import dataclass, field

from thinkjepa_cache.infra.errors import UserError


# The search's defaults, chosen by measurement (docs/planning.md, "What the planner's own actions need": on
# the pusher, 24 seeded episodes, the mean cost over every step 18/24 against the last step's 10/24; 32
# candidates 17/24 at half the search time of 64's 18/24)
COST = "l1-all"


@dataclass
class SolverOptions:
    horizon: int = 8  # steps of each candidate sequence
    samples: int = 32  # candidates per iteration
    iterations: int = 4
    elites: int = 8  # cem: the best kept to refit the distribution
    temperature: float = 0.05  # mppi: the softmax's temperature over costs
    lr: float = 0.1  # gd: Adam's step size
    momentum: float = 0.25  # cem / mppi: share of the old mean (and std) kept at each refit
    noise_beta: float = 0.0  # the candidates' noise along the horizon: power ~ 1/f^beta (0 white; iCEM's colored noise)


# What a planning grid may report, `<metric>@<solver>` (docs/planning.md#a-planning-grid): lower is better?
PLAN_METRICS = {"success": False, "final_distance": True, "steps": True, "final_latent_distance": True,
                "prediction_error": True, "persistence_error": True, "prediction_fd": True, "persistence_fd": True}
BASELINES = ("oracle", "random")  # plan's --baseline: a "solver" of a grid's [plan] without the run's predictor


@dataclass
class PlanSpec:
    """A grid's [plan] table: each cell's run planned in closed loop with every solver on the same seeded
    episodes, after its fit; `models` "" is the encoders the store recorded."""
    solvers: list[str] = field(default_factory=lambda: ["cem", "random"])
    env: str = "thinkjepa/Pusher-v0"
    env_kwargs: str = "{}"  # a JSON object, as plan --env-kwargs
    episodes: int = 4
    seed: int = 100  # the first episode's seed: the same episodes for every row and training seed
    max_steps: int = 30
    horizon: int = 8
    samples: int = SolverOptions.samples
    iterations: int = 4
    elites: int = 8
    noise_beta: float = 0.0
    execute: int = 1
    cost: str = COST
    models: str = ""
    vlm_goal: bool = False  # for the rows whose runs read VLM features
    goal_steps: int = 0  # 0: the env's own goal; N: N steps of goal_policy ahead (plan --goal-steps)
    goal_policy: str = "random"

    def solver_options(self) -> SolverOptions:
        return SolverOptions(horizon=self.horizon, samples=self.samples, iterations=self.iterations, elites=self.elites,
                             noise_beta=self.noise_beta)


def check_loop(episodes: int, max_steps: int, execute: int, horizon: int, seed: int) -> None:
    """The closed loop's numbers, as `plan` and a grid's [plan] both need them, before any work."""
    if episodes < 1 or max_steps < 1:
        raise UserError(f"--episodes and --max-steps must be >= 1, got {episodes} and {max_steps}")
    if not 1 <= execute <= horizon:
        raise UserError(f"--execute must be in 1..--horizon ({horizon}), got {execute}")
    if seed < 0:
        raise UserError(f"--seed must be >= 0, got {seed}")
