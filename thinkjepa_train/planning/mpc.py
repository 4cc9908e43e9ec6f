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
    final_latent_distance: float | None  # the latent distance at the final observation (None: random, oracle)
    seconds_per_step: dict[str, float]  # encode, search, env
    prediction_error: float | None = None  # mean L1 between the latents plans predicted and those then observed
    persistence_error: float | None = None  # the same for "nothing changes": the baseline prediction_error must beat
    prediction_fd: float | None = None  # the same pair in eval's latent FD (L2 along D, averaged over patches)
    persistence_fd: float | None = None
    latent: list[float] = field(default_factory=list)  # the latent distance to the goal at each control step, and at the end
    true: list[float] = field(default_factory=list)  # the env's distance at each control step

    def to_dict(self) -> dict:
        return asdict(self)


def predicted_for(control: int, execute: int, frames_per_step: int, steps: int) -> tuple[int, int] | None:
    """Which plan predicted the latent observed at control step `control` (control steps `execute` env steps
    apart; a latent step covers `frames_per_step` frames, a plan predicts `steps` of them): the latest
    earlier control step c and the plan's step k with c*execute + (k+1)*frames_per_step = control*execute."""
    for c in range(control - 1, -1, -1):
        gap = (control - c) * execute
        if gap > steps * frames_per_step:
            return None
        if gap % frames_per_step == 0:
            return c, gap // frames_per_step - 1
    return None


def l1(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).mean())


def fd(a: np.ndarray, b: np.ndarray) -> float:
    """Eval's latent FD between two [P, D] latents: the L2 distance along D, averaged over patches."""
    return float(np.linalg.norm(a - b, axis=-1).mean())


def prediction_error(trace: list[dict], execute: int, frames_per_step: int, metric=l1) -> tuple[float, float] | None:
    """The `metric` (mean absolute difference, or eval's FD) between each observed latent and the one a plan
    predicted for it, and the same for persistence (the latent observed when that plan was made): a predictor
    whose error is not below persistence's has learned nothing the planner can use about what its actions do."""
    if not trace or "predicted" not in trace[0]:
        return None
    errors, still = [], []
    for c, step in enumerate(trace):
        hit = predicted_for(c, execute, frames_per_step, len(trace[0]["predicted"]))
        if hit is not None and "predicted" in trace[hit[0]]:
            errors.append(metric(trace[hit[0]]["predicted"][hit[1]], step["observed"]))
            still.append(metric(trace[hit[0]]["observed"], step["observed"]))
    return (float(np.mean(errors)), float(np.mean(still))) if errors else None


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
        self.world.chose(self.plan)
        return self.plan[:self.execute].detach().cpu().numpy()


def run_episode(env, planner: Planner | None, seed: int, max_steps: int, rng: np.random.Generator | None = None,
                on_frame=None, tape: list | None = None) -> EpisodeRecord:
    """One seeded episode; `planner` None acts uniformly at random (the baseline). `tape`: the episode is
    appended to it as collect records one (lerobot_writer.Episode: each observation before its action), so
    the planner's own episodes can become training data (plan --record)."""
    from thinkjepa_cache.envs.collect import image_of  # lazy: brings av, pyarrow

    obs, info = env.reset(seed=seed)
    goal_image = info["goal_image"]
    frames, actions = [image_of(obs, env)], []
    kept = {"state": [], "reward": [], "success": [], "done": []}  # per env step, for `tape`
    states_ok = "state" in info
    if states_ok:
        kept["state"].append(np.asarray(info["state"], np.float32))
    world = planner.world if planner is not None else None
    if planner is not None:
        planner.reset(seed)
        world.begin()
    rng = rng or np.random.default_rng(seed)
    latent, true = [], []
    env_time, steps, controls, success, ended = 0.0, 0, 0, False, False
    in_latent = planner is not None and world.latent  # the oracle's distance is the true one: not recorded as latent
    own = getattr(env.unwrapped, "goal_distance_now", lambda: float("nan"))

    def distance() -> float:  # the env's info["distance"] (a wrapper's goal: GoalAhead), else its goal_distance_now()
        return float(info["distance"]) if "distance" in info else own()

    while not ended:
        if planner is not None:
            chunk = planner.act(frames, actions, goal_image)
            controls += 1
            if in_latent:
                latent.append(world.distance())
        else:
            chunk = rng.uniform(env.action_space.low, env.action_space.high)[None]
        true.append(distance())
        for a in chunk:
            t0 = time.perf_counter()
            obs, reward, terminated, truncated, info = env.step(a.astype(env.action_space.dtype))
            env_time += time.perf_counter() - t0
            frames.append(image_of(obs, env))
            actions.append(np.asarray(a, np.float32))
            if on_frame is not None:
                on_frame(frames[-1], goal_image)
            steps += 1
            success = bool(info.get("is_success", False))
            ended = success or terminated or truncated or steps >= max_steps
            kept["reward"].append(float(reward))
            kept["success"].append(success)
            kept["done"].append(ended)
            states_ok = states_ok and "state" in info
            if states_ok and not ended:
                kept["state"].append(np.asarray(info["state"], np.float32))
            if ended:
                break
    if tape is not None:
        tape.append(taped(env, frames, actions, kept, states_ok))
    final_latent = None
    if in_latent:
        world.observe(frames, actions, goal_image)
        final_latent = world.distance()
        latent.append(final_latent)
    true.append(distance())
    timings = dict(world.timings) if world is not None else {}
    controls = max(1, controls if planner is not None else steps)
    per_step = {k: timings.get(k, 0.0) / controls for k in ("encode", "search")}
    per_step["predictor"] = timings.get("predictor", 0.0) / controls
    per_step["env"] = env_time / max(1, steps)
    trace = getattr(world, "trace", None)
    errors = prediction_error(trace, planner.execute, world.f) if trace else None
    fds = prediction_error(trace, planner.execute, world.f, fd) if trace else None
    return EpisodeRecord(seed=seed, success=success, steps=steps, final_distance=true[-1], final_latent_distance=final_latent,
                         seconds_per_step=per_step, prediction_error=errors and errors[0], persistence_error=errors and errors[1],
                         prediction_fd=fds and fds[0], persistence_fd=fds and fds[1], latent=latent, true=true)


def taped(env, frames: list, actions: list, kept: dict, states_ok: bool):
    """The episode as collect records one: T observations, each before its action (the last, after the final
    action, is not kept, as in collect's), with the state, reward, success and end after each action."""
    from thinkjepa_cache.envs.collect import env_task  # lazy: brings av, pyarrow
    from thinkjepa_cache.formats.lerobot_writer import Episode  # lazy: the same

    return Episode(frames=np.stack(frames[:-1]), action=np.stack(actions).reshape(len(actions), -1),
                   state=np.stack(kept["state"]) if states_ok else None, reward=np.asarray(kept["reward"], np.float32),
                   success=np.asarray(kept["success"]), done=np.asarray(kept["done"]), task=env_task(env))


def summary(records: list[EpisodeRecord]) -> dict:
    """Mean ± std over episodes of success, steps, the final distances and the closed-loop prediction error;
    `latent_true_r`: Pearson's r of the world's distance to the goal against the true one over every
    control step (how well the cost it minimises tracks the task; None without a latent world)."""
    def ms(values):
        v = np.asarray([x for x in values if x is not None], np.float64)
        return {"mean": float(v.mean()) if v.size else None, "std": float(v.std()) if v.size else None}

    return {"episodes": len(records), "success": ms([r.success for r in records]), "steps": ms([r.steps for r in records]),
            "final_distance": ms([r.final_distance for r in records]),
            "final_latent_distance": ms([r.final_latent_distance for r in records]),
            "prediction_error": ms([r.prediction_error for r in records]),
            "persistence_error": ms([r.persistence_error for r in records]),
            "prediction_fd": ms([r.prediction_fd for r in records]), "persistence_fd": ms([r.persistence_fd for r in records]),
            "latent_true_r": latent_true_r(records),
            "seconds_per_step": {k: ms([r.seconds_per_step.get(k) for r in records])["mean"]
                                 for k in ("encode", "search", "predictor", "env")}}


def latent_true_r(records: list[EpisodeRecord]) -> float | None:
    pairs = np.asarray([(a, b) for r in records if r.latent for a, b in zip(r.latent, r.true)], np.float64)
    if len(pairs) < 3 or pairs.std(0).min() == 0:
        return None
    return float(np.corrcoef(pairs.T)[0, 1])
