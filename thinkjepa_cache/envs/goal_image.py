"""Goals an env can give: a wrapper that turns an env which knows its goal state (but shows no goal image)
into one that gives `plan` its goal image, so a peer's env plans without being edited.

The env must have the oracle's snapshot protocol, `get_state()` and `set_state(snapshot)`, and name its
goal as a snapshot: `info["goal_snapshot"]` from reset, or `goal_snapshot(env, info)` given to the wrapper.
At reset the wrapper puts the env in the goal, renders it, puts it back, and adds `info["goal_image"]`;
what the episode then does is the env's own.

    env = GoalImage(gymnasium.make("their_pkg:Env-v0", render_mode="rgb_array"))
    register_goal_image("mine/Env-goal-v0", "their_pkg:Env-v0")   # then: plan --env mine/Env-goal-v0
"""

from __future__ import annotations

from typing import Callable

import gymnasium as gym

from ..infra.errors import UserError
from .collect import image_of


class GoalImage(gym.Wrapper):
    """`env` with `info["goal_image"]` at reset, rendered from its goal snapshot."""

    def __init__(self, env: gym.Env, goal_snapshot: Callable | None = None):
        super().__init__(env)
        u = env.unwrapped
        missing = [m for m in ("get_state", "set_state") if not callable(getattr(u, m, None))]
        if missing:
            raise UserError(f"GoalImage({env.spec.id if env.spec else env}): the env has no {' or '.join(missing)}(); "
                            "rendering its goal needs the snapshot protocol (docs/planning.md, \"An env to plan in\")")
        self.goal_snapshot = goal_snapshot

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        u = self.env.unwrapped
        goal = self.goal_snapshot(self.env, info) if self.goal_snapshot is not None else info.get("goal_snapshot")
        if goal is None:
            raise UserError(f"{self.env.spec.id if self.env.spec else self.env}: reset() gives no info['goal_snapshot'] "
                            "(and GoalImage was given no goal_snapshot callable): nothing says what the goal looks like")
        here = u.get_state()
        u.set_state(goal)
        try:
            image = image_of(u.render(), self.env)
        finally:
            u.set_state(here)
        return obs, {**info, "goal_image": image}


def register_goal_image(new_id: str, env_id: str, goal_snapshot: Callable | None = None, **make_kwargs) -> None:
    """Register `new_id`: `env_id` made with `make_kwargs` and wrapped in GoalImage (for `plan --env new_id`)."""
    if new_id not in gym.registry:
        gym.register(id=new_id, entry_point=lambda **kw: GoalImage(gym.make(env_id, **{**make_kwargs, **kw}), goal_snapshot))
