"""Environments and policies the collect tests name with `--env` / `--policy module:callable`: a second,
tiny Gymnasium env with image observations (a dot that moves), one without any, and a random policy
that kills its own process once at a chosen episode and step (THINKJEPA_TEST_KILL_AT="episode,step")."""

from __future__ import annotations

import os
import signal

import gymnasium as gym
import numpy as np


class DotEnv(gym.Env):
    """A white dot on a black 32x32 image, moved by the action; success when it reaches the centre."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, render_mode=None):
        self.observation_space = gym.spaces.Box(0, 255, (32, 32, 3), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.pos = np.zeros(2)

    def _obs(self):
        img = np.zeros((32, 32, 3), np.uint8)
        y, x = np.clip(np.round(self.pos).astype(int), 0, 31)
        img[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2] = 255
        return img

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(0, 31, 2)
        return self._obs(), {"state": self.pos.astype(np.float32)}

    def step(self, action):
        self.pos = np.clip(self.pos + 3 * np.asarray(action), 0, 31)
        d = float(np.hypot(*(self.pos - 15.5)))
        return self._obs(), -d, d < 2, False, {"state": self.pos.astype(np.float32), "is_success": d < 2}


class VectorEnv(DotEnv):
    """The same dynamics, with vector observations and no render: nothing to record as video."""

    def __init__(self, render_mode=None):
        super().__init__()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.render_mode = None

    def _obs(self):
        return self.pos.astype(np.float32)


class WideDotEnv(DotEnv):
    """The dot env with a third action value (ignored): an action size other than the pusher's."""

    def __init__(self, render_mode=None):
        super().__init__()
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)

    def reset(self, *, seed=None, options=None):  # a goal image, so that plan gets as far as the action width
        obs, info = super().reset(seed=seed, options=options)
        return obs, {**info, "goal_image": obs}

    def step(self, action):
        return super().step(np.asarray(action)[:2])


for name, cls in (("DotEnv", DotEnv), ("VectorEnv", VectorEnv), ("WideDotEnv", WideDotEnv)):
    if f"thinkjepa-test/{name}-v0" not in gym.registry:
        gym.register(id=f"thinkjepa-test/{name}-v0", entry_point=cls, max_episode_steps=20)


def killer(env, seed):
    """Uniform random actions from a generator of the seed; SIGKILLs this process at THINKJEPA_TEST_KILL_AT."""
    rng = np.random.default_rng(seed)
    at = os.environ.get("THINKJEPA_TEST_KILL_AT")
    episode, step = (int(x) for x in at.split(",")) if at else (-1, -1)
    count = {"t": 0}

    def policy(obs, info):
        if seed == episode and count["t"] == step:
            os.kill(os.getpid(), signal.SIGKILL)
        count["t"] += 1
        return rng.uniform(env.action_space.low, env.action_space.high)

    return policy


class GoalDotEnv(DotEnv):
    """The dot env as a planning env: reset gives the goal (the dot at the centre) as an image, no state
    in info (a LeRobot dataset without observation.state)."""

    def reset(self, *, seed=None, options=None):
        obs, _ = super().reset(seed=seed, options=options)
        here, self.pos = self.pos, np.full(2, 15.5)
        goal = self._obs()
        self.pos = here
        return obs, {"goal_image": goal}

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info.pop("state")
        return obs, reward, terminated, truncated, info


class DiscreteDotEnv(DotEnv):
    """The dot env with four discrete moves: an action space collect and plan refuse."""

    def __init__(self, render_mode=None):
        super().__init__()
        self.action_space = gym.spaces.Discrete(4)


class NoisyDotEnv(DotEnv):
    """The dot env whose constructor writes start-up noise straight to the process's stdout and stderr
    (as SDL's XDG_RUNTIME_DIR warning does), and rejects a size other than 32."""

    def __init__(self, render_mode=None, size=32):
        os.write(1, b"ALSA lib: start-up noise on stdout\n")
        os.write(2, b"error: XDG_RUNTIME_DIR not set in the environment.\n")
        if size != 32:
            raise ValueError(f"size must be 32, got {size}")
        super().__init__()


for name, cls in (("GoalDotEnv", GoalDotEnv), ("DiscreteDotEnv", DiscreteDotEnv), ("NoisyDotEnv", NoisyDotEnv)):
    if f"thinkjepa-test/{name}-v0" not in gym.registry:
        gym.register(id=f"thinkjepa-test/{name}-v0", entry_point=cls, max_episode_steps=20)


def raising(env, seed):
    """A policy that fails at its third step, as a user's policy with a bug does."""
    count = {"t": 0}

    def policy(obs, info):
        count["t"] += 1
        if count["t"] == 3:
            raise ZeroDivisionError("division by zero in the user's policy")
        return np.zeros(2, np.float32)

    return policy


def wrong_shape(env, seed):
    return lambda obs, info: np.zeros(5, np.float32)


def out_of_range(env, seed):
    """Actions twice the action space's bound: refused, or clipped with --clip-actions."""
    return lambda obs, info: np.full(2, 2.0, np.float32)


def factory_raises(env, seed):
    raise RuntimeError("the user's factory failed")


not_callable = 42


class SnapshotDotEnv(DotEnv):
    """The dot env as a peer's env might be: it knows its goal (the centre) as a snapshot and can be put in
    any state, but gives no goal image (GoalImage renders one)."""

    def __init__(self, render_mode="rgb_array"):
        super().__init__()
        self.render_mode = render_mode

    def render(self):
        return self._obs()

    def get_state(self):
        return self.pos.copy()

    def set_state(self, snapshot):
        self.pos = np.asarray(snapshot, np.float64).copy()

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return obs, {**info, "goal_snapshot": np.full(2, 15.5)}


if "thinkjepa-test/SnapshotDotEnv-v0" not in gym.registry:
    gym.register(id="thinkjepa-test/SnapshotDotEnv-v0", entry_point=SnapshotDotEnv, max_episode_steps=20)
