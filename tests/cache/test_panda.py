"""PandaReach (panda-gym) made plannable from outside (envs/panda.py): its state read and written so that a
snapshot replays exactly, its goal rendered with the end effector on the target (the env's own success
agrees), the end effector's distance as the true one; collected through the CLI with its instruction."""

from __future__ import annotations

import numpy as np
import pytest

from thinkjepa_cache.envs.collect import CollectOptions, collect, image_of, make_env

pytestmark = pytest.mark.integration
pytest.importorskip("panda_gym", reason="the test extra installs panda-gym")


def test_panda_snapshots_replay_exactly_and_its_goal_is_the_envs_success():
    env = make_env("thinkjepa/PandaReach-v0")
    obs, info = env.reset(seed=0)
    frame = image_of(obs, env)
    assert frame.shape == (96, 96, 3) and info["goal_image"].shape == frame.shape and info["state"].shape == (9,)
    get, put = env.get_wrapper_attr("get_state"), env.get_wrapper_attr("set_state")
    distance = env.get_wrapper_attr("distance_now")
    assert info["distance"] == pytest.approx(distance()) and info["distance"] > 0.05
    rng = np.random.default_rng(0)
    for seed in range(3):
        env.reset(seed=seed)
        for a in rng.uniform(-1, 1, (5, 3)).astype(np.float32):
            env.step(a)
        snap = get()
        acts = rng.uniform(-1, 1, (8, 3)).astype(np.float32)
        first = [(env.step(a)[4]["state"], image_of(None, env)) for a in acts]
        put(snap)
        again = [(env.step(a)[4]["state"], image_of(None, env)) for a in acts]
        for (s1, f1), (s2, f2) in zip(first, again):
            assert np.array_equal(s1, s2) and np.array_equal(f1, f2)
    env.reset(seed=4)
    here = get()
    put(env.get_wrapper_attr("goal"))  # the goal: the end effector on the target, the env's own success
    assert distance() < 2e-3 and env.unwrapped.task.is_success(env.unwrapped.robot.get_ee_position(), env.unwrapped.task.goal)
    assert not np.array_equal(image_of(None, env), image_of(env.reset(seed=4)[0], env))  # the arm is elsewhere at the goal
    put(here)
    ee = env.unwrapped.robot.get_ee_position()
    obs, _, terminated, _, info = env.step(np.zeros(3, np.float32))
    assert not terminated and info["distance"] > 0.05
    # a still action keeps the arm where the restored snapshot has it (panda-gym reads the end effector from
    # pybullet's link cache, which a restore leaves at the last step's pose: links_from_joints)
    assert np.linalg.norm(env.unwrapped.robot.get_ee_position() - ee) < 5e-3
    for seed in range(3):  # and after a reset, whose goal image moved the arm to the target and back
        env.reset(seed=seed)
        ee = env.unwrapped.robot.get_ee_position()
        env.step(np.zeros(3, np.float32))
        assert np.linalg.norm(env.unwrapped.robot.get_ee_position() - ee) < 5e-3
    env.close()


def test_panda_collects_with_its_instruction(tmp_path):
    from thinkjepa_cache.datasets.lerobot import LeRobotMeta

    res = collect(tmp_path / "panda", CollectOptions(env="thinkjepa/PandaReach-v0", episodes=2, max_steps=4, seed=1))
    assert res["episodes"] == 2 and res["frames"] == 8
    meta = LeRobotMeta(tmp_path / "panda")
    assert meta.tasks == {0: "move the gripper to the green target"} and meta.fps == 25
    assert meta.features["observation.image"]["shape"] == [96, 96, 3] and meta.features["action"]["shape"] == [3]



def test_a_wrapped_env_without_its_package_or_with_a_bad_size_is_one_line():
    from thinkjepa_cache.envs.info import need
    from thinkjepa_cache.infra.errors import UserError

    with pytest.raises(UserError, match=r"^thinkjepa/X-v0 needs no-such-sim: pip install no-such-sim$"):
        need("no_such_sim_module", "thinkjepa/X-v0", "no-such-sim")
    with pytest.raises(UserError, match="thinkjepa/PandaReach-v0: size must be an integer from 16 to 512, got 8"):
        make_env("thinkjepa/PandaReach-v0", {"size": 8})
