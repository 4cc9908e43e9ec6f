"""A pusher on a table (pybullet, Gymnasium API): move a round pusher so that it pushes a box to a goal.

Observations are small top-down RGB images; actions are the pusher's planar velocity in [-1, 1]^2
(times MAX_SPEED). `reset` draws the box, the goal and the pusher from the seed and returns the goal as
an image (`info["goal_image"]`) and as a state (`info["goal_state"]`); `info["is_success"]` when the box
is within `tolerance` of the goal. DIRECT mode and a fixed step make it deterministic per seed.

`get_state` / `set_state` snapshot the simulation, so the environment itself can serve as the model a
planner searches with (the oracle baseline, docs/planning.md).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from ..infra.quiet import quiet_fds

with quiet_fds():  # pybullet prints its build time to stdout on import
    import pybullet as pb

PHYSICS_HZ = 120
CONTROL_HZ = 10
MAX_SPEED = 0.4  # m/s at |action| = 1: 4 cm per control step
TABLE = 0.3  # half-width of the square the box and the pusher stay in
BOX = 0.04  # half-extent of the box
PUSHER = 0.025  # radius of the pusher
TABLE_COLOR, BOX_COLOR, PUSHER_COLOR, GOAL_COLOR = (0.8, 0.8, 0.78, 1), (0.9, 0.2, 0.1, 1), (0.1, 0.3, 0.9, 1), (0.2, 0.7, 0.3, 1)


class PusherEnv(gym.Env):
    """Push the red box onto the goal; the state is [pusher x, y, box x, y, box yaw]."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    task = "push the red box onto the green goal"

    def __init__(self, size: int = 64, tolerance: float = 0.03, goal_distance: tuple[float, float] = (0.08, 0.14),
                 render_mode: str | None = "rgb_array", show_goal: bool = False):
        if not isinstance(size, int) or size < 16 or size % 2:
            raise ValueError(f"size must be an even number of pixels >= 16 (the mp4 frames are yuv420p), got {size!r}")
        if not tolerance > 0:
            raise ValueError(f"tolerance must be > 0 (metres), got {tolerance!r}")
        self.size, self.tolerance, self.goal_distance, self.show_goal = int(size), float(tolerance), goal_distance, show_goal
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, (self.size, self.size, 3), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.client = pb.connect(pb.DIRECT)
        self._build()
        self.goal = np.zeros(3)
        self._target = np.zeros(2)

    def _build(self) -> None:
        c = self.client
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=c)
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[1, 1, 0.01], physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[1, 1, 0.01], rgbaColor=TABLE_COLOR, physicsClientId=c)
        self.table = pb.createMultiBody(0, col, vis, basePosition=[0, 0, -0.01], physicsClientId=c)
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[BOX] * 3, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[BOX] * 3, rgbaColor=BOX_COLOR, physicsClientId=c)
        self.box = pb.createMultiBody(0.3, col, vis, basePosition=[0, 0, BOX], physicsClientId=c)
        col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=PUSHER, height=0.06, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=PUSHER, length=0.06, rgbaColor=PUSHER_COLOR, physicsClientId=c)
        self.pusher = pb.createMultiBody(1.0, col, vis, basePosition=[0.2, 0, 0.03], physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[BOX, BOX, 0.0005], rgbaColor=GOAL_COLOR, physicsClientId=c)
        self.marker = pb.createMultiBody(0, -1, vis, basePosition=[0, 0, -1], physicsClientId=c)  # the goal, drawn only if asked
        for body, friction in ((self.table, 0.5), (self.box, 0.5), (self.pusher, 0.3)):
            pb.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=c)
        # the pusher follows a moving anchor (a mocap constraint), so pushes go through the physics
        self.anchor = pb.createConstraint(self.pusher, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0.2, 0, 0.03],
                                          physicsClientId=c)
        self.view = pb.computeViewMatrix([0, -0.001, 0.9], [0, 0, 0], [0, 1, 0])
        self.proj = pb.computeProjectionMatrixFOV(fov=42, aspect=1.0, nearVal=0.1, farVal=2.0)

    # -- state -----------------------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """[pusher x, y, box x, y, box yaw] as float32."""
        (px, py, _), _ = pb.getBasePositionAndOrientation(self.pusher, physicsClientId=self.client)
        (bx, by, _), q = pb.getBasePositionAndOrientation(self.box, physicsClientId=self.client)
        yaw = pb.getEulerFromQuaternion(q)[2]
        return np.array([px, py, bx, by, yaw], np.float32)

    def _place(self, pusher_xy, box_xyyaw) -> None:
        c = self.client
        pb.resetBasePositionAndOrientation(self.pusher, [*pusher_xy, 0.03], [0, 0, 0, 1], physicsClientId=c)
        pb.resetBaseVelocity(self.pusher, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        q = pb.getQuaternionFromEuler([0, 0, float(box_xyyaw[2])])
        pb.resetBasePositionAndOrientation(self.box, [box_xyyaw[0], box_xyyaw[1], BOX], q, physicsClientId=c)
        pb.resetBaseVelocity(self.box, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self._target = np.asarray(pusher_xy, np.float64)
        pb.changeConstraint(self.anchor, [*self._target, 0.03], maxForce=200, physicsClientId=c)

    def get_state(self) -> dict:
        """A snapshot `set_state` restores exactly: the bodies, their velocities and the anchor."""
        c = self.client
        bodies = {}
        for name, body in (("pusher", self.pusher), ("box", self.box)):
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=c)
            lin, ang = pb.getBaseVelocity(body, physicsClientId=c)
            bodies[name] = (pos, orn, lin, ang)
        return {"bodies": bodies, "target": self._target.copy(), "goal": self.goal.copy()}

    def set_state(self, snap: dict) -> None:
        c = self.client
        for name, body in (("pusher", self.pusher), ("box", self.box)):
            pos, orn, lin, ang = snap["bodies"][name]
            pb.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=c)
            pb.resetBaseVelocity(body, lin, ang, physicsClientId=c)
        self._target = np.asarray(snap["target"], np.float64).copy()
        pb.changeConstraint(self.anchor, [*self._target, 0.03], maxForce=200, physicsClientId=c)
        self.goal = np.asarray(snap["goal"], np.float64).copy()

    def push_state(self) -> dict:
        """What the built-in data policies steer by (envs/policies.py): positions on the table (m), the
        distance at which the pusher touches the box, and how far one full action moves the pusher."""
        s = self.state()
        return {"agent": s[:2], "object": s[2:4], "goal": self.goal[:2], "reach": BOX + PUSHER + 0.01,
                "step": MAX_SPEED / CONTROL_HZ}

    def goal_distance_now(self) -> float:
        """The box's distance to the goal position (m): what success is measured on."""
        s = self.state()
        return float(np.hypot(s[2] - self.goal[0], s[3] - self.goal[1]))

    def distance_to(self, snap: dict) -> float:
        """The box's distance (m) to where it is in snapshot `snap`: the true distance to a goal given as a
        snapshot (envs/goal_image.py's GoalAhead)."""
        s = self.state()
        (gx, gy, _), _, _, _ = snap["bodies"]["box"]
        return float(np.hypot(s[2] - gx, s[3] - gy))

    # -- Gymnasium API ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        pb.resetSimulation(physicsClientId=self.client)  # no contact cache or solver state from the last episode
        self._build()
        rng = self.np_random
        box = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-math.pi, math.pi)])
        angle = rng.uniform(-math.pi, math.pi)
        dist = rng.uniform(*self.goal_distance)
        direction = np.array([math.cos(angle), math.sin(angle)])
        self.goal = np.array([*(box[:2] + dist * direction), box[2]])
        behind = BOX + PUSHER + 0.02 + rng.uniform(0.0, 0.04)
        side = rng.uniform(-0.5, 0.5) * BOX
        normal = np.array([-direction[1], direction[0]])
        pusher = box[:2] - behind * direction + side * normal
        # the goal image: the box on the goal, the pusher behind it, as a successful push would leave them
        self._place(self.goal[:2] - behind * direction, self.goal)
        goal_image = self._render()
        self._place(pusher, box)
        self._show_goal()
        info = {"goal_image": goal_image, "goal_state": np.array([*(self.goal[:2] - behind * direction), *self.goal],
                                                                  np.float32),
                "state": self.state(), "is_success": False}
        return self._render(), info

    def _show_goal(self) -> None:
        z = 0.0005 if self.show_goal else -1.0
        pb.resetBasePositionAndOrientation(self.marker, [self.goal[0], self.goal[1], z],
                                           pb.getQuaternionFromEuler([0, 0, float(self.goal[2])]), physicsClientId=self.client)

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0)
        self.advance(a)
        distance = self.goal_distance_now()
        success = distance < self.tolerance
        info = {"state": self.state(), "is_success": bool(success), "distance": distance}
        return self._render(), -distance, bool(success), False, info

    def advance(self, action: np.ndarray) -> None:
        """One control step without rendering (the oracle's rollouts use it)."""
        c = self.client
        substeps = PHYSICS_HZ // CONTROL_HZ
        delta = action * MAX_SPEED / PHYSICS_HZ
        for _ in range(substeps):
            self._target = np.clip(self._target + delta, -TABLE, TABLE)
            pb.changeConstraint(self.anchor, [*self._target, 0.03], maxForce=200, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)

    def _render(self) -> np.ndarray:
        _, _, rgba, _, _ = pb.getCameraImage(self.size, self.size, self.view, self.proj, renderer=pb.ER_TINY_RENDERER,
                                             physicsClientId=self.client)
        return np.asarray(rgba, np.uint8).reshape(self.size, self.size, 4)[..., :3].copy()

    def render(self):
        return self._render()

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None
