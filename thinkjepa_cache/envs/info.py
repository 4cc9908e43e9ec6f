"""A wrapper that completes a third-party env's `info` at reset and at every step: what collect records
from it (`info["state"]`, the true state behind observation.state; `info["is_success"]` as a bool)."""

from __future__ import annotations

import gymnasium as gym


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
