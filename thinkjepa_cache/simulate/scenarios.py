"""Physion-style scenarios in pybullet: seeded scene parameters and the scene builders.

Every trial has a red agent, a yellow patient and grey/blue distractors. `sample_params` draws
parameters biased toward an intended outcome; the outcome itself always comes from the engine's
contact points (see engine.run_trial), never from these intentions or from pixels.
"""

from __future__ import annotations

import math

import numpy as np

SCENARIOS = ("collide", "roll", "drop", "dominoes", "support", "contain")

RED = (0.9, 0.1, 0.1, 1.0)
YELLOW = (0.95, 0.85, 0.1, 1.0)
DISTRACTOR_COLORS = ((0.45, 0.45, 0.5, 1.0), (0.2, 0.35, 0.8, 1.0), (0.2, 0.6, 0.3, 1.0))


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _body(kind: str, size: float, mass: float, pos, color, friction: float, vel=(0, 0, 0), ang=(0, 0, 0), **extra):
    return dict(kind=kind, size=size, mass=mass, pos=list(pos), color=list(color), friction=friction,
                vel=list(vel), ang=list(ang), **extra)


def _distractors(rng, n: int, avoid_y: float = 0.35) -> list[dict]:
    """Small static-ish objects off the line of action, so they rarely matter but are always there."""
    out = []
    for k in range(n):
        side = 1 if rng.random() < 0.5 else -1
        size = _u(rng, 0.04, 0.08)
        pos = (_u(rng, -0.5, 0.6), side * _u(rng, avoid_y, 0.6), size)
        out.append(_body("box", size, _u(rng, 0.5, 2.0), pos, DISTRACTOR_COLORS[k % 3], _u(rng, 0.3, 0.8)))
    return out


def sample_params(scenario: str, rng: np.random.Generator, positive: bool) -> dict:
    """Scene parameters for one attempt: a list of bodies with roles, sizes, masses, frictions, velocities."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}")
    bodies: list[dict] = []
    if scenario == "collide":
        ps, as_ = _u(rng, 0.06, 0.1), _u(rng, 0.05, 0.08)
        patient = _body("box", ps, _u(rng, 0.5, 3.0), (_u(rng, 0.2, 0.4), _u(rng, -0.1, 0.1), ps), YELLOW, _u(rng, 0.2, 0.8))
        reach = ps + as_
        off = _u(rng, -0.5, 0.5) * reach if positive else (1 if rng.random() < 0.5 else -1) * _u(rng, 1.4, 3.0) * reach
        start = np.array([_u(rng, -0.6, -0.4), _u(rng, -0.15, 0.15), as_ + 0.001])
        target = np.array([patient["pos"][0], patient["pos"][1] + off, as_])
        d = (target - start)[:2]
        d /= np.linalg.norm(d)
        speed = _u(rng, 1.5, 3.0)
        kind = "sphere" if rng.random() < 0.5 else "box"
        agent = _body(kind, as_, _u(rng, 0.5, 3.0), start, RED, _u(rng, 0.1, 0.5), vel=(d[0] * speed, d[1] * speed, 0))
        bodies = [agent, patient] + _distractors(rng, int(rng.integers(1, 3)))
    elif scenario == "roll":
        ps, r = _u(rng, 0.06, 0.1), _u(rng, 0.04, 0.07)
        patient = _body("box", ps, _u(rng, 0.5, 2.0), (_u(rng, 0.2, 0.45), _u(rng, -0.08, 0.08), ps), YELLOW, 0.6)
        start = (_u(rng, -0.6, -0.45), patient["pos"][1] + _u(rng, -0.03, 0.03), r)
        speed = _u(rng, 1.2, 2.2) if positive else _u(rng, 0.15, 0.6)
        rolling = _u(rng, 0.001, 0.01) if positive else _u(rng, 0.02, 0.06)
        agent = _body("sphere", r, _u(rng, 0.3, 1.5), start, RED, _u(rng, 0.3, 0.8), vel=(speed, 0, 0),
                      ang=(0, speed / r, 0), rolling_friction=rolling)
        bodies = [agent, patient] + _distractors(rng, int(rng.integers(1, 3)))
    elif scenario == "drop":
        ps, as_ = _u(rng, 0.06, 0.12), _u(rng, 0.04, 0.07)
        patient = _body("box", ps, _u(rng, 1.0, 4.0), (_u(rng, -0.1, 0.1), _u(rng, -0.1, 0.1), ps), YELLOW, 0.6)
        reach = ps + as_
        ang = _u(rng, 0, 2 * math.pi)
        rad = _u(rng, 0.0, 0.5) * ps if positive else _u(rng, 1.5, 3.0) * reach
        pos = (patient["pos"][0] + rad * math.cos(ang), patient["pos"][1] + rad * math.sin(ang), _u(rng, 0.5, 0.9))
        kind = "sphere" if rng.random() < 0.5 else "box"
        agent = _body(kind, as_, _u(rng, 0.3, 2.0), pos, RED, _u(rng, 0.2, 0.8),
                      vel=(_u(rng, -0.1, 0.1), _u(rng, -0.1, 0.1), 0))
        bodies = [agent, patient] + _distractors(rng, int(rng.integers(1, 3)))
    elif scenario == "dominoes":
        h, t, w = _u(rng, 0.16, 0.22), 0.025, _u(rng, 0.08, 0.12)
        n = int(rng.integers(2, 4))  # grey dominoes before the red one
        spacing = [_u(rng, 0.35, 0.6) * h for _ in range(n + 1)]
        if not positive:
            spacing[int(rng.integers(0, n))] = _u(rng, 1.3, 1.8) * h  # a gap the chain cannot bridge
        x = -0.45
        dominoes = []
        for k in range(n + 1):
            color = RED if k == n else DISTRACTOR_COLORS[k % 3]
            dominoes.append(_body("slab", h, _u(rng, 0.2, 0.5), (x, 0, h / 2), color, _u(rng, 0.4, 0.8),
                                  ang=(0, _u(rng, 6.0, 9.0), 0) if k == 0 else (0, 0, 0), thickness=t, width=w))
            x += spacing[k]
        ps = _u(rng, 0.05, 0.08)
        patient = _body("box", ps, _u(rng, 0.3, 1.0), (x + _u(rng, -0.02, 0.04), 0, ps), YELLOW, 0.6)
        agent = dominoes[-1]
        bodies = [agent, patient] + dominoes[:-1] + _distractors(rng, 1)
    elif scenario == "support":
        s = _u(rng, 0.05, 0.07)
        levels = int(rng.integers(2, 4))
        shift = _u(rng, 0.7, 0.95) * s if positive else _u(rng, 0.0, 0.25) * s  # per-level overhang toward +x
        tower, z, x = [], 0.0, -0.15
        for k in range(levels):
            z += s
            tower.append(_body("box", s, _u(rng, 0.5, 1.5), (x, 0, z), DISTRACTOR_COLORS[k % 3], _u(rng, 0.4, 0.8)))
            z += s
            x += shift
        agent = _body("box", s, _u(rng, 0.5, 1.5), (x, 0, z + s + 0.001), RED, 0.6)
        ps = _u(rng, 0.05, 0.08)
        reach = 2 * levels * s + 0.05
        patient = _body("box", ps, _u(rng, 0.5, 2.0), (-0.15 + _u(rng, 0.45, 0.9) * reach, _u(rng, -0.03, 0.03), ps), YELLOW, 0.6)
        bodies = [agent, patient] + tower + _distractors(rng, 1)
    elif scenario == "contain":
        half, wall = _u(rng, 0.1, 0.14), 0.012
        cx = _u(rng, 0.25, 0.4)
        pr = _u(rng, 0.03, 0.045)
        patient = _body("sphere", pr, _u(rng, 0.2, 0.6), (cx, 0, pr), YELLOW, 0.6)
        container = _body("container", half, 0.0, (cx, 0, 0), DISTRACTOR_COLORS[0], 0.6, wall=wall, height=_u(rng, 0.08, 0.12))
        ar = _u(rng, 0.03, 0.045)
        start = np.array([_u(rng, -0.6, -0.4), _u(rng, -0.05, 0.05), _u(rng, 0.3, 0.5)])
        land = np.array([cx + _u(rng, -0.4, 0.4) * half, _u(rng, -0.4, 0.4) * half])
        if not positive:
            land[1] = (1 if rng.random() < 0.5 else -1) * _u(rng, 2.0, 3.5) * half
        flight = _u(rng, 0.45, 0.6)
        g = 9.81
        vel = ((land[0] - start[0]) / flight, (land[1] - start[1]) / flight, (0.15 - start[2] + 0.5 * g * flight**2) / flight)
        agent = _body("sphere", ar, _u(rng, 0.2, 0.8), start, RED, 0.5, vel=vel)
        bodies = [agent, patient, container] + _distractors(rng, 1, avoid_y=0.45)
    return {"scenario": scenario, "bodies": bodies}
