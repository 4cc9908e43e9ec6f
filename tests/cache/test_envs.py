"""Our pusher environment (thinkjepa/Pusher-v0): the Gymnasium API, determinism per seed, the goal given
at reset, success reachable by pushing, and snapshots the oracle planner relies on."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import thinkjepa_cache.envs  # noqa: F401  (registers thinkjepa/*)
from thinkjepa_cache.envs import PUSHER
from thinkjepa_cache.envs.pusher import BOX, PUSHER as PUSHER_RADIUS

pytestmark = pytest.mark.unit


def scripted(env) -> np.ndarray:
    """Go behind the box (seen from the goal), then push through it toward the goal."""
    s, goal = env.state(), env.goal[:2]
    d = goal - s[2:4]
    d /= np.linalg.norm(d) + 1e-9
    behind = s[2:4] - d * (BOX + PUSHER_RADIUS + 0.01)
    to_behind = behind - s[:2]
    if np.linalg.norm(to_behind) > 0.015:
        return np.clip(to_behind / 0.04, -1, 1)
    return np.clip(d * min(1.0, np.linalg.norm(goal - s[2:4]) / 0.04 + 0.2), -1, 1)


def test_reset_gives_pixels_and_the_goal_and_is_deterministic_per_seed():
    env = gym.make(PUSHER)
    obs, info = env.reset(seed=3)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
    assert info["goal_image"].shape == obs.shape and not np.array_equal(info["goal_image"], obs)
    assert info["goal_state"].shape == (5,) and info["state"].shape == (5,) and info["is_success"] is False
    a = [env.step(np.array([0.5, -0.3], np.float32))[0] for _ in range(5)]
    obs2, info2 = env.reset(seed=3)
    b = [env.step(np.array([0.5, -0.3], np.float32))[0] for _ in range(5)]
    assert np.array_equal(obs, obs2) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(env.reset(seed=4)[0], obs)
    env.close()


def test_pushing_reaches_the_goal_and_random_actions_mostly_do_not():
    env = gym.make(PUSHER)
    reached = 0
    for seed in range(4):
        env.reset(seed=seed)
        for _ in range(40):
            _, reward, terminated, truncated, info = env.step(scripted(env.unwrapped))
            if terminated or truncated:
                break
        reached += info["is_success"]
        assert info["is_success"] == (info["distance"] < env.unwrapped.tolerance) and reward == -info["distance"]
    assert reached == 4
    rng = np.random.default_rng(0)
    lucky = 0
    for seed in range(4):
        env.reset(seed=seed)
        for _ in range(40):
            *_, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2))
            if terminated or truncated:
                break
        lucky += info["is_success"]
    assert lucky <= 1
    env.close()


def test_a_snapshot_restores_the_simulation_exactly():
    env = gym.make(PUSHER).unwrapped
    env.reset(seed=1)
    for _ in range(3):
        env.step(scripted(env))
    snap = env.get_state()
    first = [env.step(np.array([0.7, 0.2]))[0] for _ in range(4)]
    env.set_state(snap)
    again = [env.step(np.array([0.7, 0.2]))[0] for _ in range(4)]
    assert all(np.array_equal(x, y) for x, y in zip(first, again))
    env.close()


def test_an_episode_does_not_depend_on_the_episodes_before_it():
    """A resumed collection starts episode e in a fresh process: it must equal episode e recorded after others."""
    def episode(env, seed):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        return [env.step(rng.uniform(-1, 1, 2))[4]["state"] for _ in range(12)]

    first = gym.make(PUSHER)
    for seed in (0, 1):
        episode(first, seed)
    after_others = episode(first, 2)
    fresh = episode(gym.make(PUSHER), 2)
    assert all(np.array_equal(a, b) for a, b in zip(after_others, fresh))
