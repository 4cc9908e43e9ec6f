"""panda-gym's PandaReach (a Franka arm in pybullet, the goal-conditioned benchmark of Gallouédec et al.)
made plannable without editing it: `thinkjepa/PandaReach-v0` renders its frames from a fixed camera, reads
and writes its state from outside, and, inside GoalImage, shows as the goal image the arm with its
end effector at the target (inverse kinematics), with the end effector's distance to it (m) as
`info["distance"]`.

Another kind of env than our pusher and PushT: a 7-joint arm in 3-D, actions the end effector's
displacement in [-1, 1]^3 (5 cm per step at 1), 96x96 frames at 25 fps, no object to push.
`pip install panda-gym` (or `thinkjepa[panda]`).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from .goal_image import GoalImage
from .info import WithInfo, int_option, need

TASK = "move the gripper to the green target"
TOLERANCE = 0.05  # m: panda-gym's own success threshold
DOWN = np.array([1.0, 0.0, 0.0, 0.0])  # the end effector pointing down, as panda-gym's own IK keeps it
IK_ROUNDS = 30
CAMERA = {"render_distance": 0.9, "render_yaw": 50.0, "render_pitch": -30.0, "render_target_position": (-0.05, 0.0, 0.2)}  # the whole arm in view


def get_state(env) -> dict:
    """A snapshot: pybullet's saved state (every body's pose and velocity, and the contact cache, so a
    replay is exact where the gripper touches the table) with panda-gym's target, and where the end
    effector is. Each holds a little of pybullet's memory until the env closes: a few per control step."""
    u = env.unwrapped
    return {"id": int(u.save_state()), "ee": tuple(float(x) for x in u.robot.get_ee_position())}


def set_state(env, snap: dict) -> None:
    u = env.unwrapped
    u.restore_state(snap["id"])
    u.sim.set_base_pose("target", u.task.goal, np.array([0.0, 0.0, 0.0, 1.0]))  # the ghost target is not in the physics


def links_from_joints(sim) -> None:
    """panda-gym reads the end effector (its observations, and the start of every action's inverse kinematics)
    from pybullet's getLinkState, which answers the link poses of the last simulation step, not of joints
    restored or reset since: a restored snapshot's first action would start from where the arm was before.
    This env's sim computes them from the joints (forward kinematics) at every read instead, which after a
    step is the same pose."""
    client, bodies = sim.physics_client, sim._bodies_idx

    def position(body: str, link: int) -> np.ndarray:
        return np.array(client.getLinkState(bodies[body], link, computeForwardKinematics=True)[0])

    def velocity(body: str, link: int) -> np.ndarray:
        return np.array(client.getLinkState(bodies[body], link, computeLinkVelocity=True, computeForwardKinematics=True)[6])

    sim.get_link_position, sim.get_link_velocity = position, velocity


def goal_snapshot(env, info: dict) -> dict:
    """The arm at rest with its end effector on the target: pybullet's inverse kinematics from the reset pose,
    repeated from where each answer puts the arm (one answer is centimetres off) until within a millimetre."""
    u = env.unwrapped
    robot, client = u.robot, u.sim.physics_client
    body = u.sim._bodies_idx[robot.body_name]
    here = get_state(env)
    goal = np.asarray(u.task.goal)
    try:
        for _ in range(IK_ROUNDS):
            angles = robot.inverse_kinematics(link=robot.ee_link, position=goal, orientation=DOWN)
            for j, a in zip(robot.joint_indices, (*angles[:7], 0.0, 0.0)):  # the arm's 7 joints; the blocked fingers closed
                client.resetJointState(body, int(j), float(a), targetVelocity=0.0)
            if np.linalg.norm(robot.get_ee_position() - goal) < 1e-3:
                break
        return {"id": int(u.save_state()), "ee": tuple(float(x) for x in goal)}
    finally:
        set_state(env, here)


def distance(env, goal: dict) -> float:
    """The end effector's distance to where it is in `goal` (m): to the target, for the env's own goal."""
    return float(np.linalg.norm(env.unwrapped.robot.get_ee_position() - np.asarray(goal["ee"])))


class WithState(WithInfo):
    """info["state"] = [end effector x, y, z, its velocity, the target x, y, z] (m, m/s): what collect records
    as observation.state (the probes' true state)."""

    def completed(self, obs: dict, info: dict) -> dict:
        return {**info, "is_success": bool(info.get("is_success", False)),
                "state": np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float32)}


def make_panda_reach(size: int = 96, **kwargs) -> GoalImage:
    """panda-gym's PandaReach-v3, rendered at `size` x `size` from CAMERA, in GoalImage (registered as
    thinkjepa/PandaReach-v0); its TimeLimit (50 steps) is dropped: ours (40) is outside."""
    need("panda_gym", "thinkjepa/PandaReach-v0", "panda-gym")  # registers PandaReach-v3
    int_option("thinkjepa/PandaReach-v0", "size", size, 16, 512)
    kwargs.setdefault("render_mode", "rgb_array")
    camera = {**CAMERA, "render_target_position": np.array(CAMERA["render_target_position"])}
    env = WithState(gym.make("PandaReach-v3", render_width=size, render_height=size, **camera, **kwargs).env)
    links_from_joints(env.unwrapped.sim)
    wrapped = GoalImage(env, goal_snapshot, get_state=get_state, set_state=set_state, distance=distance,
                        render=lambda e: e.unwrapped.render())
    wrapped.task = TASK  # the episodes' instruction (collect's env_task); panda-gym's own `task` is its Task object
    wrapped.tolerance = TOLERANCE
    return wrapped
