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


def test_the_builtin_policies_drive_pusht_by_target_positions():
    """push_state() with position actions (envs/pusht.py): the built-in policies' moves become targets near
    the agent, inside the board; random pushes move the T further than uniform random targets, and `near`
    keeps the agent closer to it."""
    from thinkjepa_cache.envs.collect import record_episode
    from thinkjepa_cache.envs.policies import builtin_policy

    env = make_env("thinkjepa/PushT-v0")

    def recorded(policy):
        moved, apart, reach = [], [], []
        for seed in range(300, 306):
            ep = record_episode(env, builtin_policy(policy, env, seed), seed, 40, "t", policy)
            moved.append(np.linalg.norm(np.diff(ep.state[:, 2:4], axis=0), axis=1).sum())  # the T's path, board px
            apart.append(np.linalg.norm(ep.state[:, :2] - ep.state[:, 2:4], axis=1).mean())
            reach.append(np.linalg.norm(ep.action - ep.state[:len(ep.action), :2], axis=1).max())  # target - agent
            assert env.action_space.contains(ep.action[0]) and (ep.action >= 0).all() and (ep.action <= 512).all()
        return np.mean(moved), np.mean(apart), max(reach)

    random, push, near = recorded("random"), recorded("push"), recorded("near")
    assert push[0] > 1.5 * random[0], (push, random)
    assert near[1] < 0.7 * random[1], (near, random)
    assert push[2] < 2 * 60 and near[2] < 2 * 60 < random[2]  # moves of a step or so (STEP = 60 px), not board-wide jumps


def test_a_frame_skip_step_is_k_control_steps_with_the_target_held():
    """thinkjepa/PushT-v0's frame_skip (DINO-WM's PushT frameskip): one step is k of gym-pusht's steps with
    the same target, bit for bit (the physics runs k times as many substeps; one frame drawn), so the oracle's
    replays and the planner's steps see the same motion; a bad value is one line."""
    from thinkjepa_cache.infra.errors import UserError

    skip, plain = make_env("thinkjepa/PushT-v0", {"frame_skip": 5}), make_env("thinkjepa/PushT-v0")
    a, b = skip.reset(seed=3)[0], plain.reset(seed=3)[0]
    draw = held_uniform(skip.action_space, 3, 1)
    for _ in range(4):
        act = draw().astype(np.float32)
        a, *_, ia = skip.step(act)
        for _ in range(5):
            b, *_, ib = plain.step(act)
        assert np.array_equal(ia["state"], ib["state"]) and np.array_equal(a, b)
    with pytest.raises(UserError, match="frame_skip must be an integer from 1 to 50"):
        make_env("thinkjepa/PushT-v0", {"frame_skip": 0})
