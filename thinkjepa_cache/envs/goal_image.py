"""Goals an env can give: wrappers that turn an env which knows its goal state (but shows no goal image)
into one that gives `plan` its goal image, so a peer's env plans without being edited.

A goal is a snapshot of the env's state. The env has the snapshot protocol, `get_state()` and
`set_state(snapshot)` on its unwrapped env, or the wrapper is given `get_state(env)` / `set_state(env, s)`
callables that read and write it from outside (and `render(env)`, where the env's render() draws other
than its observations). At reset the wrapper puts the env in the goal, renders it,
puts it back, and adds `info["goal_image"]`; given a `distance(env, goal)` callable (or an unwrapped
`distance_to(goal)`), every reset and step also carries `info["distance"]`, the true distance that
plan.json reports.

  GoalImage  the env's own goal: `info["goal_snapshot"]` from reset, or `goal_snapshot(env, info)`
  GoalAhead  the state `steps` steps of a data policy ahead of the reset state (DINO-WM's evaluation, so
             every goal is reachable within a horizon's reach; `plan --goal-steps N`); success is the
             distance below `tolerance`, since the env's own `is_success` is about its own goal

    env = GoalImage(gymnasium.make("their_pkg:Env-v0", render_mode="rgb_array"))
    register_goal_image("mine/Env-goal-v0", "their_pkg:Env-v0")   # then: plan --env mine/Env-goal-v0
"""

from __future__ import annotations

from typing import Callable

import gymnasium as gym

from ..infra.errors import UserError
from .collect import image_of
from .policies import POLICIES, builtin_policy, is_builtin


def _name(env) -> str:
    return env.spec.id if env.spec else str(env)


def _method(env, name: str) -> Callable | None:
    """`name` of the env or of a wrapper around it (a GoalImage inside a GoalAhead), if callable."""
    try:
        fn = env.get_wrapper_attr(name)
    except AttributeError:
        return None
    return fn if callable(fn) else None


class GoalImage(gym.Wrapper):
    """`env` with `info["goal_image"]` at reset, rendered from its goal snapshot (and `info["distance"]`
    to it when a distance is known)."""

    def __init__(self, env: gym.Env, goal_snapshot: Callable | None = None, get_state: Callable | None = None,
                 set_state: Callable | None = None, distance: Callable | None = None, render: Callable | None = None):
        super().__init__(env)
        own_get, own_set, own_distance = (_method(env, m) for m in ("get_state", "set_state", "distance_to"))
        missing = [m for m, given in (("get_state", get_state or own_get), ("set_state", set_state or own_set)) if given is None]
        if missing:
            raise UserError(f"GoalImage({_name(env)}): the env has no {' or '.join(missing)}() and none was given; "
                            "rendering its goal needs the snapshot protocol (docs/planning.md, \"An env to plan in\")")
        self._get = get_state or (lambda e: own_get())
        self._set = set_state or (lambda e, s: own_set(s))
        self._distance = distance or (own_distance and (lambda e, goal: own_distance(goal)))
        self._render = render or (lambda e: e.unwrapped.render())  # an image like the observations
        self.goal_snapshot = goal_snapshot
        self.goal = None  # this episode's goal snapshot

    def get_state(self):
        return self._get(self.env)

    def set_state(self, snapshot) -> None:
        self._set(self.env, snapshot)

    def distance_to(self, goal) -> float:
        if self._distance is None:
            raise UserError(f"{_name(self.env)}: no distance_to(goal) and GoalImage was given no distance callable")
        return float(self._distance(self.env, goal))

    def distance_now(self) -> float:
        """The true distance to this episode's goal (NaN without a distance)."""
        return self.distance_to(self.goal) if self._distance is not None else float("nan")

    def goal_of(self, info: dict, seed: int | None):
        goal = self.goal_snapshot(self.env, info) if self.goal_snapshot is not None else info.get("goal_snapshot")
        if goal is None:
            raise UserError(f"{_name(self.env)}: reset() gives no info['goal_snapshot'] (and GoalImage was given no "
                            "goal_snapshot callable): nothing says what the goal looks like")
        return goal

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.goal = self.goal_of(info, kwargs.get("seed"))
        here = self.get_state()
        self.set_state(self.goal)
        try:
            image = image_of(self._render(self.env), self.env)
        finally:
            self.set_state(here)
        return obs, self._with_distance({**info, "goal_image": image})

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._with_distance(info)

    def _with_distance(self, info: dict) -> dict:
        return {**info, "distance": self.distance_now()} if self._distance is not None else info


DRAWS = 10  # GoalAhead: tries at a goal the episode does not start in


class GoalAhead(GoalImage):
    """The goal is where `steps` steps of a data policy (collect's built-in `policy`, seeded by the reset's
    seed) take the env from its reset state; the episode then starts from the reset state itself.
    Success: the true distance to that goal below `tolerance` (default: the env's own `tolerance`); a goal
    within it of the start is drawn again (an episode that starts at its goal measures nothing)."""

    def __init__(self, env: gym.Env, steps: int, policy: str = "random", action_repeat: int = 1,
                 tolerance: float | None = None, **snapshot):
        super().__init__(env, **snapshot)
        if steps < 1:
            raise UserError(f"--goal-steps must be >= 1 (0: the env's own goal), got {steps}")
        if self._distance is None:
            raise UserError(f"--goal-steps: {_name(env)} has no distance_to(goal) and none was given; a goal of the "
                            "data policy's needs a true distance to it (docs/planning.md, \"An env to plan in\")")
        if tolerance is None:
            try:
                tolerance = env.get_wrapper_attr("tolerance")
            except AttributeError:
                tolerance = float("nan")
        self.tolerance = float(tolerance)
        if not self.tolerance > 0:
            raise UserError(f"--goal-steps: {_name(env)} has no tolerance attribute; give GoalAhead(tolerance=...)")
        if not is_builtin(policy):
            raise UserError(f"--goal-policy {policy!r}: give one of {', '.join(POLICIES)} or mix:NAME=WEIGHT,...")
        builtin_policy(policy, env, 0, action_repeat)  # a policy the env cannot run (push_state): refused here
        self.steps, self.policy, self.action_repeat = steps, policy, action_repeat

    def goal_of(self, info: dict, seed: int | None):
        """The policy's state after `steps` steps; a goal already reached at the start (the policy moved
        nothing that the distance measures) is drawn again, with the next seed, up to DRAWS times (then
        the farthest of them)."""
        here = self.get_state()
        u = self.env.unwrapped
        drawn = []  # (distance from the start, goal)
        try:
            for draw in range(DRAWS):
                act = builtin_policy(self.policy, self.env, 10_000 + 1_000 * draw + (seed or 0), self.action_repeat)
                obs, step_info = None, info  # the policy's draws are not the episode's own
                for _ in range(self.steps):
                    obs, _, terminated, truncated, step_info = u.step(act(obs, step_info))
                    if terminated or truncated:
                        break
                goal = self.get_state()
                self.set_state(here)
                drawn.append((self.distance_to(goal), goal))
                if drawn[-1][0] >= self.tolerance:
                    break
            return max(drawn, key=lambda d: d[0])[1]  # the first far enough, else the farthest
        finally:
            self.set_state(here)

    def _with_distance(self, info: dict) -> dict:
        d = self.distance_now()
        return {**info, "distance": d, "is_success": bool(d < self.tolerance)}

    def step(self, action):
        obs, reward, _, truncated, info = self.env.step(action)
        info = self._with_distance(info)
        return obs, reward, info["is_success"], truncated, info  # the env's own success is about its own goal


def register_goal_image(new_id: str, env_id: str, goal_snapshot: Callable | None = None, **make_kwargs) -> None:
    """Register `new_id`: `env_id` made with `make_kwargs` and wrapped in GoalImage (for `plan --env new_id`)."""
    if new_id not in gym.registry:
        gym.register(id=new_id, entry_point=lambda **kw: GoalImage(gym.make(env_id, **{**make_kwargs, **kw}), goal_snapshot))

