"""Closed-loop model-predictive control: observe, search action sequences with a world, execute the first
actions, repeat until success or the step limit; what each episode did, recorded."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from .solvers import Solver


@dataclass
class EpisodeRecord:
    seed: int
    success: bool
    steps: int
    final_distance: float  # the env's true distance to the goal (the pusher: the box's, in m)
    final_latent_distance: float | None  # the world's cost at the final observation (None: random)
    seconds_per_step: dict[str, float]  # encode, search, env
    latent: list[float] = field(default_factory=list)  # the world's distance to the goal at each control step
    true: list[float] = field(default_factory=list)  # the env's distance at each control step

    def to_dict(self) -> dict:
        return asdict(self)


class Planner:
    """A solver over a world's cost: `act(frames, actions, goal_image)` -> the next actions [execute, A]."""

    def __init__(self, world, solver: Solver, low: np.ndarray, high: np.ndarray, execute: int = 1, seed: int = 0):
        self.world, self.solver, self.execute = world, solver, execute
        self.low, self.high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        self.generator = torch.Generator().manual_seed(seed)
        self.plan: torch.Tensor | None = None

    def reset(self, seed: int) -> None:
        self.generator.manual_seed(seed)
        self.plan = None

    def act(self, frames: list[np.ndarray], actions: list[np.ndarray], goal_image: np.ndarray) -> np.ndarray:
        self.world.observe(frames, actions, goal_image)
        t0 = time.perf_counter()
        init = None
        if self.plan is not None:  # warm start: the last plan shifted by what was executed, its end held
            rest = self.plan[self.execute:]
            init = torch.cat([rest, rest[-1:].expand(self.execute, -1)])
        self.plan = self.solver.minimise(self.world.cost, self.low, self.high, self.generator, init)
        self.world.timings["search"] = self.world.timings.get("search", 0.0) + time.perf_counter() - t0
        return self.plan[:self.execute].detach().cpu().numpy()


def run_episode(env, planner: Planner | None, seed: int, max_steps: int, rng: np.random.Generator | None = None,
                on_frame=None) -> EpisodeRecord:
    """One seeded episode; `planner` None acts uniformly at random (the baseline)."""
    from thinkjepa_cache.collect import image_of

    obs, info = env.reset(seed=seed)
    goal_image = info["goal_image"]
    frames, actions = [image_of(obs, env)], []
    world = planner.world if planner is not None else None
    if planner is not None:
        planner.reset(seed)
        world.timings = {}
    rng = rng or np.random.default_rng(seed)
    latent, true = [], []
    env_time, steps, success, ended = 0.0, 0, False, False
    distance = getattr(env.unwrapped, "goal_distance_now", lambda: float("nan"))
    while not ended:
        if planner is not None:
            chunk = planner.act(frames, actions, goal_image)
            latent.append(world.distance())
        else:
            chunk = rng.uniform(env.action_space.low, env.action_space.high)[None]
        true.append(distance())
        for a in chunk:
            t0 = time.perf_counter()
            obs, _, terminated, truncated, info = env.step(a.astype(env.action_space.dtype))
            env_time += time.perf_counter() - t0
            frames.append(image_of(obs, env))
            actions.append(np.asarray(a, np.float32))
            if on_frame is not None:
                on_frame(frames[-1], goal_image)
            steps += 1
            success = bool(info.get("is_success", False))
            ended = success or terminated or truncated or steps >= max_steps
            if ended:
                break
    final_latent = None
    if planner is not None:
        world.observe(frames, actions, goal_image)
        final_latent = world.distance()
        latent.append(final_latent)
    true.append(distance())
    timings = dict(world.timings) if world is not None else {}
    controls = max(1, len(latent) - 1) if planner is not None else max(1, steps)
    per_step = {k: timings.get(k, 0.0) / controls for k in ("encode", "search")}
    per_step["predictor"] = timings.get("predictor", 0.0) / controls
    per_step["env"] = env_time / max(1, steps)
    return EpisodeRecord(seed=seed, success=success, steps=steps, final_distance=true[-1],
                         final_latent_distance=final_latent, seconds_per_step=per_step, latent=latent, true=true)


def summary(records: list[EpisodeRecord]) -> dict:
    """Mean ± std over episodes of success, steps and the final distances."""
    def ms(values):
        v = np.asarray([x for x in values if x is not None], np.float64)
        return {"mean": float(v.mean()) if v.size else None, "std": float(v.std()) if v.size else None}

    return {"episodes": len(records), "success": ms([r.success for r in records]), "steps": ms([r.steps for r in records]),
            "final_distance": ms([r.final_distance for r in records]),
            "final_latent_distance": ms([r.final_latent_distance for r in records]),
            "seconds_per_step": {k: ms([r.seconds_per_step.get(k) for r in records])["mean"]
                                 for k in ("encode", "search", "predictor", "env")}}
