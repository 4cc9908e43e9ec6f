"""The built-in data policies of `collect --policy` (thinkjepa_cache/envs/policies.py): the weak policy moves
the object more than random actions, the noisy expert reaches the goal, a mixture draws per episode, all
seeded; an env that cannot say where things are, and a bad mixture, are one line."""

from __future__ import annotations

import numpy as np
import pytest

from thinkjepa_cache.envs import PUSHER
from thinkjepa_cache.envs.collect import load_policy, make_env, policy_factory, record_episode
from thinkjepa_cache.envs.policies import builtin_policy, parse_mix
from thinkjepa_cache.infra.errors import UserError

pytestmark = pytest.mark.unit
SEEDS = range(300, 308)


@pytest.fixture(scope="module")
def env():
    e = make_env(PUSHER)
    yield e
    e.close()


def box_moved(env, policy: str) -> tuple[list[float], int]:
    """Per episode the length of the box's path (m), and how many episodes reached the goal."""
    moved, reached, _ = recorded(env, policy)
    return moved, reached


def recorded(env, policy: str) -> tuple[list[float], int, float]:
    """box_moved's figures, and the pusher's mean distance to the box over every step (m)."""
    moved, reached, apart = [], 0, []
    for seed in SEEDS:
        ep = record_episode(env, builtin_policy(policy, env, seed), seed, 0, "t", policy)
        moved.append(float(np.linalg.norm(np.diff(ep.state[:, 2:4], axis=0), axis=1).sum()))
        reached += bool(ep.success.any())
        apart.extend(np.linalg.norm(ep.state[:, :2] - ep.state[:, 2:4], axis=1))
    return moved, reached, float(np.mean(apart))


def test_push_moves_the_box_more_than_random_and_the_expert_reaches_the_goal(env):
    random_moved, _ = box_moved(env, "random")
    push_moved, _ = box_moved(env, "push")
    _, expert_reached = box_moved(env, "expert")
    assert np.mean(push_moved) > 3 * np.mean(random_moved), (push_moved, random_moved)
    assert expert_reached >= 7, expert_reached


def test_near_keeps_random_actions_next_to_the_box(env):
    """`near` (stable-worldmodel's weak policy): uniform actions, the pusher kept near the box, so the box
    moves more than under random actions and the actions are not one direction held, as push's are."""
    random_moved, _, random_apart = recorded(env, "random")
    near_moved, _, near_apart = recorded(env, "near")
    assert near_apart < 0.7 * random_apart, (near_apart, random_apart)
    assert np.mean(near_moved) > 1.5 * np.mean(random_moved), (near_moved, random_moved)
    near = record_episode(env, builtin_policy("near", env, 300), 300, 30, "t").action
    push = record_episode(env, builtin_policy("push", env, 300), 300, 30, "t").action
    turn = {k: np.mean(np.sum(a[1:] * a[:-1], 1) / (np.linalg.norm(a[1:], axis=1) * np.linalg.norm(a[:-1], axis=1)))
            for k, a in (("near", near), ("push", push))}  # mean cosine between successive actions
    assert turn["near"] < 0.5 < turn["push"], turn


def test_policies_are_seeded_and_a_mixture_draws_one_per_episode(env):
    for spec in ("random", "near", "push", "expert"):
        a = record_episode(env, builtin_policy(spec, env, 5), 5, 10, "t").action
        b = record_episode(env, builtin_policy(spec, env, 5), 5, 10, "t").action
        assert np.array_equal(a, b), spec
    mix = "mix:expert=0.5,random=0.5"
    picks = [record_episode(env, load_policy(mix, env, s, 1), s, 10, "t").action for s in range(12)]
    same_as = [next(n for n in ("expert", "random") if np.array_equal(p, record_episode(
        env, builtin_policy(n, env, s), s, 10, "t").action)) for s, p in zip(range(12), picks)]
    assert set(same_as) == {"expert", "random"}
    assert parse_mix("mix:expert=3,push=1") == {"expert": 0.75, "push": 0.25}


def test_mistakes_are_one_line():
    for spec, says in (("mix:expert=x", "mix:NAME=WEIGHT"), ("mix:flail=1", "mix:NAME=WEIGHT"), ("mix:push=0", "sum to 0"),
                       ("pushy", "module:callable")):
        with pytest.raises(UserError, match=says):
            policy_factory(spec, 1)
    with pytest.raises(UserError, match="expert steers every step"):
        policy_factory("expert", 3)
    import gymnasium as gym

    other = gym.make("CartPole-v1")
    with pytest.raises(UserError, match="push_state"):
        builtin_policy("push", other, 0)


def test_a_wrappers_push_state_and_position_actions():
    """push_state() may come from a wrapper; `actions: position` turns a move into the agent's position plus
    that many steps (clipped to the space); an unknown kind is one line."""
    import gymnasium as gym

    from thinkjepa_cache.envs.policies import as_action, push_state

    class Declared(gym.Wrapper):
        kind = "position"

        def push_state(self):
            return {"agent": (0.5, 0.5), "object": (0.8, 0.5), "goal": (0.0, 0.0), "reach": 0.1, "step": 0.2,
                    "actions": self.kind}

    space = gym.spaces.Box(0.0, 1.0, (2,))
    wrapped = Declared(gym.make("CartPole-v1"))
    s = push_state(wrapped)
    assert s["actions"] == "position" and s["agent"].dtype == np.float64
    assert np.allclose(as_action(s, np.array([1.0, -0.5]), space), [0.7, 0.4])
    assert np.allclose(as_action(s, np.array([4.0, 0.0]), space), [1.0, 0.5])  # clipped to the space
    assert np.allclose(as_action(s | {"actions": "velocity"}, np.array([0.3, -0.2]), space), [0.3, 0.0])
    Declared.kind = "teleport"
    with pytest.raises(UserError, match="'teleport'"):
        push_state(wrapped)
