"""Built-in data policies for `collect --policy`: what the recorded episodes show decides what a world
model can learn from them (REFERENCE 8: random actions rarely move the object; stable-worldmodel's "weak
policy" keeps random actions within reach of it; DINO-WM's PushT data are noisy expert replays).

  random          uniform over the action space, each draw held --action-repeat steps
  near            uniform random actions while the agent is near the object, a step back toward it when
                  it strays (stable-worldmodel's weak policy, literally): every kind of action, near the object,
                  as a planner's candidates are
  push            random pushes (the weak policy's kind of data): every few steps a random direction, and
                  the object pushed along it, with action noise, so the object moves about at random
  expert          a noisy scripted expert: go behind the object, push it toward the goal; Gaussian noise
  mix:A=p,B=q     each episode draws one of the named policies with those weights (seeded per episode)

`near`, `push` and `expert` need the positions an env knows: `push_state()` on the env or one of its wrappers,
returning a dict with `agent`, `object` and `goal` (x, y in the frame the actions move the agent in),
`reach` (the distance at which the agent touches the object), `step` and, optionally, `actions`:
"velocity" (the default: action (1, 0) moves the agent one `step` along +x; our pusher) or "position"
(the action is where the agent is driven to, as PushT's are: a full move puts that target `step` from
the agent). The policies plan in moves (a full step is length 1) and turn them into either kind of action
(docs/datasets.md, "Recording episodes: `collect`").
"""

from __future__ import annotations

from typing import Callable

import gymnasium as gym
import numpy as np

from ..infra.errors import UserError

Policy = Callable[[object, dict], np.ndarray]  # policy(obs, info) -> action


ACTION_KINDS = ("velocity", "position")


def push_state(env) -> dict:
    """The positions `near`, `push` and `expert` steer by (the env's or a wrapper's push_state()), as float
    arrays, and the kind of its actions."""
    try:
        fn = env.get_wrapper_attr("push_state")
    except AttributeError:
        fn = None
    if not callable(fn):
        raise UserError(f"{env.spec.id if env.spec else env}: the near, push and expert policies need "
                        "push_state() -> {agent, object, goal, reach, step} on the env or a wrapper "
                        "(docs/datasets.md); use --policy random or a policy of your own")
    s = fn()
    kind = s.get("actions", "velocity")
    if kind not in ACTION_KINDS:
        raise UserError(f"push_state()['actions'] is {kind!r}: give one of {', '.join(ACTION_KINDS)}")
    return ({k: np.asarray(s[k], np.float64) for k in ("agent", "object", "goal")}
            | {k: float(s[k]) for k in ("reach", "step")} | {"actions": kind})


def _toward(delta: np.ndarray, space, step: float) -> np.ndarray:
    """The move along `delta`: a full step, or less for a gap under one step."""
    n = float(np.linalg.norm(delta))
    a = np.zeros(space.shape, np.float64)
    if n > 1e-9:
        a[:2] = delta / n * min(1.0, n / step)
    return a


def as_action(s: dict, move: np.ndarray, space) -> np.ndarray:
    """The env's action for `move` (in steps): the move itself for velocity actions, the agent's position
    plus `move` steps for position actions; clipped to the action space."""
    a = np.array(move, np.float64)
    if s["actions"] == "position":
        a[:2] = s["agent"] + a[:2] * s["step"]
    return np.clip(a, space.low, space.high).astype(space.dtype)


def held_uniform(space, seed: int, action_repeat: int) -> Callable[[], np.ndarray]:
    """A draw uniform over the action space (float64), each held `action_repeat` calls, seeded."""
    rng = np.random.default_rng(seed)
    held = {"action": None, "left": 0}

    def draw():
        if held["left"] == 0:
            held["action"] = rng.uniform(space.low, space.high)
            held["left"] = action_repeat
        held["left"] -= 1
        return held["action"]

    return draw


def random_policy(env, seed: int, action_repeat: int = 1) -> Policy:
    space = env.action_space
    draw = held_uniform(space, seed, action_repeat)
    return lambda obs, info: draw().astype(space.dtype)


def steer(s: dict, goal: np.ndarray, space) -> np.ndarray:
    """The scripted push: behind the object (as seen from `goal`), around its side if in front of it, then
    through it toward `goal`."""
    to_goal = goal - s["object"]
    d = float(np.linalg.norm(to_goal))
    direction = to_goal / d if d > 1e-9 else np.zeros(2)
    behind = s["object"] - direction * s["reach"]
    off = behind - s["agent"]
    ahead = float(np.dot(s["agent"] - s["object"], direction))
    if np.linalg.norm(off) > 0.5 * s["reach"] or ahead > -0.5 * s["reach"]:
        side = np.array([-direction[1], direction[0]])
        return _toward(off + (side * s["reach"] if ahead > -0.5 * s["reach"] else 0.0), space, s["step"])
    return _toward(direction * max(d, s["reach"]), space, s["step"])


def weak_push_policy(env, seed: int, action_repeat: int = 1, noise: float = 0.3, hold: int = 8) -> Policy:
    """Random pushes: every `hold` steps (times --action-repeat) a new random direction, and the object
    pushed along it (the scripted push toward a point that way), with action noise: the object moves
    about at random, in every direction, as the weak policy's data shows it."""
    push_state(env)  # refused here, before anything is recorded, for an env that cannot say where things are
    rng = np.random.default_rng(seed)
    space = env.action_space
    aim = {"goal": None, "left": 0}

    def policy(obs, info):
        s = push_state(env)
        if aim["left"] == 0:
            angle = rng.uniform(-np.pi, np.pi)
            aim["goal"] = s["object"] + 4.0 * s["reach"] * np.array([np.cos(angle), np.sin(angle)])
            aim["left"] = hold * action_repeat
        aim["left"] -= 1
        return as_action(s, steer(s, aim["goal"], space) + rng.normal(0.0, noise, space.shape), space)

    return policy


def near_policy(env, seed: int, action_repeat: int = 1, radius: float = 1.5) -> Policy:
    """Uniform random actions, each held --action-repeat steps, while the agent is within `radius` x reach
    of the object; beyond it, a full step back toward the object plus a random one, halved: the data
    show what arbitrary actions do next to the object (pushes, glancing touches and misses alike)."""
    space = env.action_space
    # uniform over the action space's moves: the space itself for velocity actions, a step each way for position ones
    moves = space if push_state(env)["actions"] == "velocity" else gym.spaces.Box(-1.0, 1.0, space.shape)
    draw = held_uniform(moves, seed, action_repeat)

    def policy(obs, info):
        s = push_state(env)
        a = draw()
        if np.linalg.norm(s["object"] - s["agent"]) > radius * s["reach"]:
            a = 0.5 * (_toward(s["object"] - s["agent"], space, s["step"]) + a)
        return as_action(s, a, space)

    return policy


def expert_policy(env, seed: int, action_repeat: int = 1, noise: float = 0.3) -> Policy:
    """Behind the object (as seen from the goal), then push it toward the goal; Gaussian action noise."""
    push_state(env)
    rng = np.random.default_rng(seed)
    space = env.action_space

    def policy(obs, info):
        s = push_state(env)
        return as_action(s, steer(s, s["goal"], space) + rng.normal(0.0, noise, space.shape), space)

    return policy


POLICIES: dict[str, Callable] = {"random": random_policy, "near": near_policy, "push": weak_push_policy,
                                  "expert": expert_policy}


def parse_mix(spec: str) -> dict[str, float]:
    """`mix:expert=0.5,push=0.5` -> their weights (normalised); anything else is one line."""
    body = spec.removeprefix("mix:")
    weights = {}
    for part in body.split(","):
        name, _, w = part.partition("=")
        try:
            weight = float(w)
        except ValueError:
            weight = float("nan")
        if name not in POLICIES or not weight >= 0:
            raise UserError(f"--policy {spec!r}: give mix:NAME=WEIGHT,... over {', '.join(POLICIES)} with weights >= 0")
        weights[name] = weight
    total = sum(weights.values())
    if total <= 0:
        raise UserError(f"--policy {spec!r}: the weights sum to 0")
    return {k: v / total for k, v in weights.items()}


def is_builtin(spec: str) -> bool:
    return spec in POLICIES or spec.startswith("mix:")


def builtin_policy(spec: str, env, seed: int, action_repeat: int = 1) -> Policy:
    """The built-in policy `spec` names for the episode reset with `seed`."""
    if spec.startswith("mix:"):
        weights = parse_mix(spec)
        names = sorted(weights)
        pick = np.random.default_rng([seed, 7]).choice(len(names), p=[weights[n] for n in names])
        spec = names[int(pick)]
    return POLICIES[spec](env, seed, action_repeat)
