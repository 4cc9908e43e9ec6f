"""Record a Gymnasium environment's episodes as a LeRobot v3.0 dataset (`thinkjepa-cache collect`).

Episode e is reset with seed `seed + e` and its policy draws from a generator seeded by (seed, e), so
an episode is the same whether it is recorded first or after a restart. Each finished episode is kept
under `<out>/.episodes/` (one file, written by rename); a killed collection resumes at the first missing
episode, and the dataset files are written from all of them at the end (lerobot_writer.py).
"""

from __future__ import annotations

import importlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .infra.errors import UserError
from .infra.jsonio import atomic_write
from .lerobot_writer import Episode, write_dataset

OPTIONS_FILE = "collect.json"
STAGING = ".episodes"


@dataclass
class CollectOptions:
    env: str = "thinkjepa/Pusher-v0"
    episodes: int = 64
    policy: str = "random"  # random | module:callable (a factory: (env, seed) -> policy(obs, info) -> action)
    action_repeat: int = 1  # random: hold each drawn action this many steps
    max_steps: int = 0  # 0: the env's own time limit
    seed: int = 0
    env_kwargs: dict = field(default_factory=dict)
    task: str = ""  # the episodes' task string (LeRobot's language instruction); default: the env's own


def parse_env_kwargs(text: str) -> dict:
    """--env-kwargs: a JSON object for gymnasium.make; anything else is one line."""
    try:
        kwargs = json.loads(text)
    except ValueError as e:
        raise UserError(f"--env-kwargs: not JSON ({e})") from None
    if not isinstance(kwargs, dict):
        raise UserError("--env-kwargs: give a JSON object, e.g. '{\"size\": 64}'")
    return kwargs


def make_env(env_id: str, env_kwargs: dict | None = None):
    """gymnasium.make with our environments registered; an unknown id or bad kwargs is one line."""
    import gymnasium as gym

    from . import envs  # noqa: F401  (registers thinkjepa/*; lazy: brings gymnasium)

    kwargs = dict(env_kwargs or {})
    kwargs.setdefault("render_mode", "rgb_array")
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as e:
        raise UserError(f"--env {env_id}: {e}") from None
    except TypeError as e:
        raise UserError(f"--env {env_id}: bad --env-kwargs ({e})") from None


def image_of(obs, env) -> np.ndarray:
    """The observation as an RGB image [H, W, 3] uint8: the observation itself when it is one, else the
    env's render(); anything else is one line (the dataset and the planner need pixels)."""
    if isinstance(obs, np.ndarray) and obs.ndim == 3 and obs.shape[-1] == 3 and obs.dtype == np.uint8:
        return obs
    if isinstance(obs, dict) and isinstance(obs.get("pixels"), np.ndarray):
        return image_of(obs["pixels"], env)
    frame = env.render() if getattr(env, "render_mode", None) == "rgb_array" else None
    if isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[-1] == 3:
        return frame.astype(np.uint8)
    raise UserError(f"{env.spec.id if env.spec else env}: neither its observations nor render() are RGB images "
                    "[H, W, 3] uint8 (pass --env-kwargs '{\"render_mode\": \"rgb_array\"}' if it has one)")


def load_policy(spec: str, env, seed: int, action_repeat: int) -> Callable:
    """The policy of one episode: `random` (uniform over the action space, each draw held action_repeat
    steps) or `module:callable`, a factory called as factory(env, seed) that returns policy(obs, info)."""
    if spec == "random":
        rng = np.random.default_rng(seed)
        space = env.action_space
        held = {"action": None, "left": 0}

        def random_policy(obs, info):
            if held["left"] == 0:
                held["action"] = rng.uniform(space.low, space.high).astype(space.dtype)
                held["left"] = action_repeat
            held["left"] -= 1
            return held["action"]

        return random_policy
    module, _, name = spec.partition(":")
    if not name:
        raise UserError(f"--policy {spec!r}: give 'random' or 'module:callable'")
    try:
        factory = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise UserError(f"--policy {spec}: cannot load it ({type(e).__name__}: {e})") from None
    return factory(env, seed)


def record_episode(env, policy: Callable, seed: int, max_steps: int, task: str) -> Episode:
    obs, info = env.reset(seed=seed)
    frames, actions, states, rewards, success, done = [], [], [], [], [], []
    low, high = env.action_space.low, env.action_space.high
    t = 0
    while True:
        frames.append(image_of(obs, env))
        if "state" in info:
            states.append(np.asarray(info["state"], np.float32))
        action = np.asarray(policy(obs, info), np.float32).reshape(env.action_space.shape)
        if not np.isfinite(action).all():
            raise UserError(f"the policy returned a non-finite action at step {t}: {action.tolist()}")
        action = np.clip(action, low, high)
        obs, reward, terminated, truncated, info = env.step(action)
        t += 1
        ended = bool(terminated or truncated or (max_steps and t >= max_steps))
        actions.append(action)
        rewards.append(float(reward))
        success.append(bool(info.get("is_success", False)))
        done.append(ended)
        if ended:
            break
    state = np.stack(states) if len(states) == len(frames) else None
    return Episode(frames=np.stack(frames), action=np.stack(actions), state=state, reward=np.asarray(rewards, np.float32),
                   success=np.asarray(success), done=np.asarray(done), task=task)


def check_out(out: Path, opts: CollectOptions) -> None:
    """A new folder, or a collection with the same options (more episodes may be asked for); never a
    folder we did not make."""
    mine = out / OPTIONS_FILE
    if mine.is_file():
        saved = json.loads(mine.read_text())
        now = asdict(opts)
        diff = [k for k in now if k != "episodes" and saved.get(k) != now[k]]
        if diff:
            raise UserError(f"{out}: collected with other options ({', '.join(f'{k}={saved.get(k)!r}' for k in diff)}); "
                            "rerun with them to resume, or collect into a new folder")
        return
    if out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: not empty and not a collection (no {OPTIONS_FILE}); collect into a new folder")


def collect(out: Path, opts: CollectOptions, progress: Callable[[int], None] = lambda n=1: None) -> dict:
    """Record opts.episodes episodes into `out` (resuming), then write the LeRobot dataset; returns a summary."""
    if opts.episodes < 1 or opts.action_repeat < 1 or opts.max_steps < 0:
        raise UserError("--episodes and --action-repeat must be >= 1, --max-steps >= 0")
    out = Path(out)
    check_out(out, opts)
    env = make_env(opts.env, opts.env_kwargs)
    try:
        image_of(env.reset(seed=opts.seed)[0], env)  # an env without pixels stops here, before anything is written
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / OPTIONS_FILE, json.dumps(asdict(opts), indent=2))
        staging = out / STAGING
        staging.mkdir(exist_ok=True)
        task = opts.task or getattr(env.unwrapped, "task", "") or f"reach the goal of {opts.env}"
        fps = int(env.metadata.get("render_fps") or 10)
        resumed = 0
        for e in range(opts.episodes):
            path = staging / f"episode_{e:06d}.npz"
            if path.is_file():
                resumed += 1
            else:
                policy = load_policy(opts.policy, env, opts.seed + e, opts.action_repeat)
                record_episode(env, policy, opts.seed + e, opts.max_steps, task).save(path)
            progress(1)
        episodes = [Episode.load(staging / f"episode_{e:06d}.npz") for e in range(opts.episodes)]
        write_dataset(out, episodes, fps=fps)
    finally:
        env.close()
    return {"episodes": opts.episodes, "resumed": resumed, "frames": sum(len(ep.frames) for ep in episodes),
            "successes": sum(bool(ep.success.any()) for ep in episodes)}
