"""Run one trial in pybullet (DIRECT mode, CPU TinyRenderer): contacts from the engine, frames on request.

pybullet is single-threaded and deterministic in DIRECT mode, so the same parameters give the same
contacts and the same pixels; a test re-simulates stored trials to prove the labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..infra.quiet import quiet_fds

with quiet_fds():  # pybullet prints its build time to stdout on import
    import pybullet as pb

PHYSICS_HZ = 240
FLOOR_COLOR = (0.82, 0.8, 0.76, 1.0)


@dataclass
class TrialResult:
    """What the engine says happened: per rendered frame, did the agent touch the patient."""

    contact_frames: np.ndarray  # [T] bool
    frames: np.ndarray | None  # [T, H, W, 3] uint8 when rendered

    @property
    def label(self) -> bool:
        return bool(self.contact_frames.any())

    @property
    def first_contact_frame(self) -> int:
        hits = np.flatnonzero(self.contact_frames)
        return int(hits[0]) if hits.size else -1


def _create(client: int, b: dict) -> int:
    kind, s = b["kind"], b["size"]
    if kind == "sphere":
        col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=s, physicsClientId=client)
        vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=s, rgbaColor=b["color"], physicsClientId=client)
    elif kind == "box":
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[s, s, s], physicsClientId=client)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[s, s, s], rgbaColor=b["color"], physicsClientId=client)
    elif kind == "slab":  # a domino: size is its height
        he = [b["thickness"] / 2, b["width"] / 2, s / 2]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=he, physicsClientId=client)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=he, rgbaColor=b["color"], physicsClientId=client)
    elif kind == "container":  # open box: floor-less walls, fixed in place
        half, wall, h = s, b["wall"], b["height"]
        walls = [([half, 0, h / 2], [wall, half, h / 2]), ([-half, 0, h / 2], [wall, half, h / 2]),
                 ([0, half, h / 2], [half, wall, h / 2]), ([0, -half, h / 2], [half, wall, h / 2])]
        col = pb.createCollisionShapeArray([pb.GEOM_BOX] * 4, halfExtents=[w[1] for w in walls],
                                           collisionFramePositions=[w[0] for w in walls], physicsClientId=client)
        vis = pb.createVisualShapeArray([pb.GEOM_BOX] * 4, halfExtents=[w[1] for w in walls],
                                        visualFramePositions=[w[0] for w in walls], rgbaColors=[b["color"]] * 4,
                                        physicsClientId=client)
    else:
        raise ValueError(f"unknown body kind {kind!r}")
    body = pb.createMultiBody(b["mass"], col, vis, basePosition=b["pos"], physicsClientId=client)
    pb.changeDynamics(body, -1, lateralFriction=b["friction"], rollingFriction=b.get("rolling_friction", 0.0),
                      restitution=0.3, physicsClientId=client)
    pb.resetBaseVelocity(body, b["vel"], b["ang"], physicsClientId=client)
    return body


def _camera(size: int):
    view = pb.computeViewMatrix(cameraEyePosition=[0.0, -1.0, 0.6], cameraTargetPosition=[0.0, 0.0, 0.02],
                                cameraUpVector=[0, 0, 1])
    proj = pb.computeProjectionMatrixFOV(fov=50, aspect=1.0, nearVal=0.05, farVal=5.0)
    return view, proj


def run_trial(params: dict, frames: int, fps: int, size: int = 64, render: bool = False) -> TrialResult:
    """Simulate `frames` video frames at `fps` (PHYSICS_HZ substeps); bodies[0] is the agent, [1] the patient."""
    client = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=client)
        pb.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=client)
        floor_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[2, 2, 0.01], physicsClientId=client)
        floor_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[2, 2, 0.01], rgbaColor=FLOOR_COLOR, physicsClientId=client)
        floor = pb.createMultiBody(0, floor_col, floor_vis, basePosition=[0, 0, -0.01], physicsClientId=client)
        pb.changeDynamics(floor, -1, lateralFriction=0.6, physicsClientId=client)
        ids = [_create(client, b) for b in params["bodies"]]
        agent, patient = ids[0], ids[1]
        substeps = PHYSICS_HZ // fps
        contact = np.zeros(frames, dtype=bool)
        images = np.zeros((frames, size, size, 3), dtype=np.uint8) if render else None
        view, proj = _camera(size)
        for t in range(frames):
            if render:  # frame t shows the state at time t / fps, before stepping on
                _, _, rgba, _, _ = pb.getCameraImage(size, size, view, proj, renderer=pb.ER_TINY_RENDERER,
                                                     physicsClientId=client)
                images[t] = np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[..., :3]
            if pb.getContactPoints(bodyA=agent, bodyB=patient, physicsClientId=client):
                contact[t] = True
            for _ in range(substeps):
                pb.stepSimulation(physicsClientId=client)
                if not contact[t] and pb.getContactPoints(bodyA=agent, bodyB=patient, physicsClientId=client):
                    contact[t] = True
        return TrialResult(contact_frames=contact, frames=images)
    finally:
        pb.disconnect(physicsClientId=client)
