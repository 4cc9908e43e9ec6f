"""What wrapping a third-party env takes (pusht.py, panda.py): its package imported, or one line naming
what to install; an integer option checked; and a wrapper that completes its `info` at reset and at every
step with what collect records (`info["state"]`, the true state behind observation.state;
`info["is_success"]` as a bool)."""

from __future__ import annotations

import importlib

import gymnasium as gym

from ..infra.errors import UserError


def need(module: str, env_id: str, package: str) -> None:
    """Import `module` (registering its envs), or one line: `env_id` needs `package`, and how to install it."""
    try:
        importlib.import_module(module)
    except ModuleNotFoundError:
        raise UserError(f"{env_id} needs {package}: pip install {package}") from None


def int_option(env_id: str, name: str, value, lo: int, hi: int) -> None:
    """An env's integer keyword argument within [lo, hi], or one line saying so."""
    if not (isinstance(value, int) and lo <= value <= hi):
        raise UserError(f"{env_id}: {name} must be an integer from {lo} to {hi}, got {value!r}")


class WithInfo(gym.Wrapper):
    """Every reset's and step's info passed through `completed(obs, info) -> info` (a subclass's)."""

    def completed(self, obs, info: dict) -> dict:
        raise NotImplementedError

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self.completed(obs, info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self.completed(obs, info)
