"""PushT (gym-pusht, the planning literature's benchmark: DINO-WM, LeRobot) made plannable without editing
it: `thinkjepa/PushT-v0` is gym-pusht's pixel env inside GoalImage, with its state read and written from
outside (it has no get_state / set_state of its own), its goal pose rendered as the goal image and the
T block's distance to it (board pixels of 512) as `info["distance"]`.

Another kind of env than our pusher: 96x96 frames drawn by pygame, actions the agent's absolute target
position in [0, 512]^2 (a PD controller drives it there), a T-shaped block. `pip install gym-pusht`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from .goal_image import GoalImage
from .info import WithInfo, int_option, need

TASK = "push the grey T block onto the green T"
TOLERANCE = 10.0  # board pixels of mean corner error: success toward a goal of GoalAhead's (the env's own is coverage > 0.95)


def get_state(env) -> dict:
    """The bodies' positions and velocities: all that the next step depends on."""
    u = env.unwrapped
    return {"agent": (tuple(u.agent.position), tuple(u.agent.velocity)),
            "block": (tuple(u.block.position), float(u.block.angle), tuple(u.block.velocity), float(u.block.angular_velocity))}


def set_state(env, snap: dict) -> None:
    """Put the bodies where `snap` has them, without stepping the physics (gym-pusht's own _set_state steps
    it once, and sets the angle last, so its pose depends on the angle before), and update the shapes so
    that the next render draws them there."""
    u = env.unwrapped
    (pos, vel), (bpos, angle, bvel, bang) = snap["agent"], snap["block"]
    u.agent.position, u.agent.velocity = pos, vel
    u.block.angle = angle  # first: pymunk turns a body about its centre of gravity, which moves its position
    u.block.position, u.block.velocity, u.block.angular_velocity = bpos, bvel, bang
    for body in (u.agent, u.block):
        u.space.reindex_shapes_for_body(body)


def goal_snapshot(env, info: dict) -> dict:
    """The env's own goal: the block on the green T (coverage 1, its success), at rest; the agent where
    reset put it."""
    u = env.unwrapped
    x, y, angle = (float(v) for v in u.goal_pose)
    return {"agent": (tuple(u.agent.position), (0.0, 0.0)), "block": ((x, y), angle, (0.0, 0.0), 0.0)}


def distance(env, goal: dict) -> float:
    """The T's pose error in board pixels (the board is 512 wide): the mean distance between its corners now
    and where they are in `goal` (0 only in the same position and angle; about the centre's distance when
    only the position is off)."""
    u = env.unwrapped
    (gx, gy), angle, _, _ = goal["block"]
    corners = np.array([tuple(v) for shape in u.block.shapes for v in shape.get_vertices()])  # [K, 2], the body's frame
    now = np.array([tuple(u.block.local_to_world(tuple(v))) for v in corners])
    c, s = np.cos(angle), np.sin(angle)
    there = corners @ np.array([[c, s], [-s, c]]) + np.array([gx, gy])  # world = position + R(angle) @ corner
    return float(np.linalg.norm(now - there, axis=1).mean())


REACH = 60.0  # board px from the T's centre of gravity at which the agent (radius 15) touches it: the bar is 120 long
STEP = 60.0  # board px from the agent at which a full move of the built-in policies puts its target (the PD
#             controller covers about a quarter of that gap in one control step from rest)


class WithState(WithInfo):
    """info["state"] = [agent x, y, block x, y, angle] (board pixels, radians): what collect records as
    observation.state (the probes' true state); push_state() for the built-in near, push and expert
    policies (envs/policies.py), whose moves become target positions here."""

    def push_state(self) -> dict:
        u = self.env.unwrapped
        return {"agent": tuple(u.agent.position), "object": tuple(u.block.local_to_world(u.block.center_of_gravity)),
                "goal": tuple(u.goal_pose[:2]), "reach": REACH, "step": STEP, "actions": "position"}

    def completed(self, obs, info: dict) -> dict:
        return {**info, "state": np.concatenate([info["pos_agent"], info["block_pose"]]).astype(np.float32)}


def make_pusht(frame_skip: int = 1, **kwargs) -> GoalImage:
    """gym-pusht's PushT with pixel observations, in GoalImage (registered as thinkjepa/PushT-v0).

    `frame_skip` k: one step holds its target position for k of gym-pusht's control steps (0.1 s each) and
    draws the last frame only, so that a step shows visible motion (DINO-WM's PushT frameskip is 5); the
    oracle's replays and the planner's steps go through the same step."""
    need("gym_pusht", "thinkjepa/PushT-v0", "gym-pusht")  # registers gym_pusht/PushT-v0
    int_option("thinkjepa/PushT-v0", "frame_skip", frame_skip, 1, 50)
    kwargs.setdefault("obs_type", "pixels")
    env = WithState(gym.make("gym_pusht/PushT-v0", **kwargs).env)  # its TimeLimit (300 steps) dropped: ours is outside
    u = env.unwrapped
    substeps = round(1 / (u.dt * u.control_hz)) * frame_skip  # physics steps of dt in one step (10 per 0.1 s)
    u.control_hz = 1 / (u.dt * substeps)
    assert int(1 / (u.dt * u.control_hz)) == substeps, "gym-pusht's step would round its substeps otherwise"
    u.task = TASK
    wrapped = GoalImage(env, goal_snapshot, get_state=get_state, set_state=set_state, distance=distance,
                        render=lambda e: e.unwrapped.get_obs())  # its render() is a 680 px view with the action drawn
    wrapped.tolerance = TOLERANCE
    return wrapped
