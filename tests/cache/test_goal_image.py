"""GoalImage (thinkjepa_cache/envs/goal_image.py): an env that knows its goal state but shows no goal image
is given one (rendered in its goal snapshot, the episode left where reset put it), so `plan` accepts it
unedited; an env without the snapshot protocol or without a goal is one line."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest

from conftest import TESTS
from thinkjepa_cache.envs.goal_image import GoalImage, register_goal_image
from thinkjepa_cache.infra.errors import UserError

pytestmark = pytest.mark.unit
sys.path.insert(0, str(TESTS / "lerobot"))
import policies  # noqa: E402  (registers thinkjepa-test/*)


def test_the_goal_is_rendered_in_the_goal_snapshot_and_the_episode_left_as_reset_made_it():
    from thinkjepa_train.experiments.planning import check_plannable

    plain = gym.make("thinkjepa-test/SnapshotDotEnv-v0")
    with pytest.raises(UserError, match="goal_image"):
        check_plannable(plain, "thinkjepa-test/SnapshotDotEnv-v0", 0)
    env = GoalImage(gym.make("thinkjepa-test/SnapshotDotEnv-v0"))
    obs, info = env.reset(seed=3)
    centre = policies.SnapshotDotEnv()
    centre.pos = np.full(2, 15.5)
    assert np.array_equal(info["goal_image"], centre._obs())
    assert np.array_equal(obs, env.unwrapped._obs()) and not np.array_equal(obs, info["goal_image"])
    check_plannable(env, "wrapped", 0)
    register_goal_image("thinkjepa-test/SnapshotDotEnv-goal-v0", "thinkjepa-test/SnapshotDotEnv-v0")
    _, info = gym.make("thinkjepa-test/SnapshotDotEnv-goal-v0").reset(seed=3)
    assert np.array_equal(info["goal_image"], centre._obs())


def test_an_env_without_snapshots_or_a_goal_is_one_line():
    with pytest.raises(UserError, match="get_state or set_state"):
        GoalImage(gym.make("thinkjepa-test/DotEnv-v0"))
    env = GoalImage(gym.make("thinkjepa-test/SnapshotDotEnv-v0"), goal_snapshot=lambda env, info: None)
    with pytest.raises(UserError, match="goal_snapshot"):
        env.reset(seed=0)


def test_a_goal_some_data_policy_steps_ahead_is_rendered_reachable_and_its_own_success():
    """GoalAhead (plan --goal-steps): the goal is the state N random steps ahead of the reset state, the episode
    starts at the reset state itself, and success is the true distance to that goal below the tolerance."""
    from thinkjepa_cache.envs.collect import make_env
    from thinkjepa_cache.envs.goal_image import GoalAhead

    plain = make_env("thinkjepa/Pusher-v0")
    obs0, info0 = plain.reset(seed=5)
    ahead = GoalAhead(make_env("thinkjepa/Pusher-v0"), steps=6)
    obs, info = ahead.reset(seed=5)
    assert info["distance"] >= ahead.tolerance and not info["is_success"]  # never a goal the episode starts in
    assert np.array_equal(obs, obs0)  # the episode starts where reset put it
    assert not np.array_equal(info["goal_image"], info0["goal_image"])  # not the env's own goal
    u = ahead.unwrapped
    here = u.get_state()
    u.set_state(ahead.goal)
    assert np.array_equal(u.render(), info["goal_image"])  # the goal image is the goal snapshot drawn
    # a micrometre: pybullet restores a pose through the body's inertial frame, exact only to float round-off
    # (1.9e-9 m on pybullet 3.2.6 with numpy 1.26, the lowest versions CI runs)
    assert ahead.distance_now() == pytest.approx(0.0, abs=1e-6)
    u.set_state(here)
    assert info["distance"] == pytest.approx(u.distance_to(ahead.goal)) and info["is_success"] == (info["distance"] < u.tolerance)
    u.set_state(ahead.goal)
    *_, terminated, _, info = ahead.step(np.zeros(2, np.float32))
    assert info["is_success"] and terminated and info["distance"] < u.tolerance  # its own success, not the env's goal's
    again = GoalAhead(make_env("thinkjepa/Pusher-v0"), steps=6)
    assert np.array_equal(again.reset(seed=5)[1]["goal_image"], ahead.reset(seed=5)[1]["goal_image"])  # seeded
    with pytest.raises(UserError, match="distance_to"):
        GoalAhead(gym.make("thinkjepa-test/SnapshotDotEnv-v0"), steps=3)
    with pytest.raises(UserError, match="goal-steps must be >= 1 "):
        GoalAhead(make_env("thinkjepa/Pusher-v0"), steps=0)
