"""PushT (gym-pusht) made plannable from outside (envs/pusht.py): its state read and written without
stepping it, its goal rendered as the goal image the env's own success agrees with, the T's pose error as
the true distance; the second environment of docs/planning.md, collected and built through the CLI."""

from __future__ import annotations

import numpy as np
import pytest

from thinkjepa_cache.envs.collect import make_env
from thinkjepa_cache.envs.policies import held_uniform

pytestmark = pytest.mark.integration
pytest.importorskip("gym_pusht", reason="the test extra installs gym-pusht")


def test_pusht_snapshots_replay_and_its_goal_is_the_envs_success():
    env = make_env("thinkjepa/PushT-v0")
    obs, info = env.reset(seed=0)
    assert obs.shape == (96, 96, 3) and info["goal_image"].shape == obs.shape and info["state"].shape == (5,)
    get, put = env.get_wrapper_attr("get_state"), env.get_wrapper_attr("set_state")
    distance = env.get_wrapper_attr("distance_now")
    for seed in range(4):  # a snapshot replays: exactly, or within pymunk's cached contact impulses (not in it)
        env.reset(seed=seed)
        draw = held_uniform(env.action_space, seed, 2)
        for _ in range(10):
            env.step(draw().astype(np.float32))
        snap = get()
        acts = [draw().astype(np.float32) for _ in range(12)]
        first = [(env.step(a)[0], distance()) for a in acts]
        put(snap)
        again = [(env.step(a)[0], distance()) for a in acts]
        assert max(abs(a[1] - b[1]) for a, b in zip(first, again)) < 0.5  # board pixels of 512
        assert np.mean([np.array_equal(a[0], b[0]) for a, b in zip(first, again)]) > 0.5
    env.reset(seed=0)
    snap = get()
    put(env.get_wrapper_attr("goal"))
    assert env.unwrapped._get_coverage() == pytest.approx(1.0)  # the goal snapshot is gym-pusht's own success
    assert env.get_wrapper_attr("distance_now")() == pytest.approx(0.0, abs=1e-9)
    assert np.array_equal(env.unwrapped.get_obs(), info["goal_image"])
    put(snap)
    assert env.get_wrapper_attr("distance_now")() > 10  # board pixels
