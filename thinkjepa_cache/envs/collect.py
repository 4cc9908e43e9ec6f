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

from ..formats.lerobot_writer import COLLECTION_FILE, STAGING, Episode, staged_file, write_dataset
from ..infra.errors import UserError
from ..infra.jsonio import atomic_write
from ..infra.quiet import quiet_fds
from .policies import POLICIES, builtin_policy, is_builtin, parse_mix
from .recording import check_renders_alike


@dataclass
class CollectOptions:
    env: str = "thinkjepa/Pusher-v0"
    episodes: int = 64
    policy: str = "random"  # random | push | expert | mix:A=p,... (policies.py) | module:callable (a factory: (env, seed) -> policy)
    action_repeat: int = 1  # random and push: hold each drawn action this many steps
    max_steps: int = 0  # 0: the env's own time limit
    seed: int = 0
    env_kwargs: dict = field(default_factory=dict)
    task: str = ""  # the episodes' task string (LeRobot's language instruction); default: the env's own
    clip_actions: bool = False  # a policy's out-of-range action: refused (False) or clipped and counted (True)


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
    """gymnasium.make with our environments registered. The env's constructor is the user's code (or a
    third party's): whatever it raises (an unknown id, a module that does not import, kwargs it rejects)
    is one line naming the call, never reported as our bug."""
    import gymnasium as gym

    kwargs = dict(env_kwargs or {})
    kwargs.setdefault("render_mode", "rgb_array")
    call = f"gymnasium.make({env_id!r}" + "".join(f", {k}={v!r}" for k, v in kwargs.items()) + ")"
    try:
        with quiet_fds():  # the env's own start-up output (a renderer's warnings) stays off our lines
            return gym.make(env_id, **kwargs)
    except gym.error.Error as e:
        raise UserError(f"--env {env_id}: {e}") from None
    except ModuleNotFoundError as e:
        raise UserError(f"--env {env_id}: its module {e.name!r} cannot be imported ({call}); install it or fix the id") from None
    except Exception as e:  # noqa: BLE001  (the env's own constructor rejected its arguments)
        raise UserError(f"--env {env_id}: {call} raised {type(e).__name__}: {_first_line(e)} "
                        "(check --env-kwargs)") from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0][:200] if text else "(no message)"


def env_task(env) -> str:
    """The episodes' task string (LeRobot's language instruction): a `task` string on the env or one of its
    wrappers (the outermost), else one naming the env."""
    try:
        task = env.get_wrapper_attr("task")
    except AttributeError:
        task = None
    return task if isinstance(task, str) and task else f"reach the goal of {env.spec.id if env.spec else env}"


def first_reset(env, env_id: str, seed: int) -> tuple:
    """env.reset(seed=seed) as the first call after make_env: a renderer's start-up output kept off the
    terminal, and whatever the env's reset raises one line naming it."""
    try:
        with quiet_fds():
            return env.reset(seed=seed)
    except Exception as e:  # noqa: BLE001  (the env's own reset)
        raise UserError(f"--env {env_id}: reset(seed={seed}) raised {type(e).__name__}: {_first_line(e)}") from None


def box_actions(env, env_id: str):
    """The env's action space if it is a bounded float Box (what the dataset stores and the planner
    searches); any other space is refused before anything is written."""
    import gymnasium as gym

    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise UserError(f"--env {env_id}: its action space is {space}; collect and plan need a Box of float actions "
                        "(wrap a Discrete env in an ActionWrapper that maps a Box to it)")
    if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
        raise UserError(f"--env {env_id}: its action space {space} is unbounded; give it finite low and high")
    return space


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


def policy_factory(spec: str, action_repeat: int) -> Callable | None:
    """The factory `--policy module:callable` names, imported and checked to be callable (None for a built-in
    policy, whose mixture is checked here), before anything is written; a --action-repeat it would ignore is
    refused."""
    if is_builtin(spec):
        if spec.startswith("mix:"):
            parse_mix(spec)
        if action_repeat != 1 and spec == "expert":
            raise UserError("--action-repeat applies to --policy random and push; the expert steers every step")
        return None
    module, _, name = spec.partition(":")
    if not module or not name:
        raise UserError(f"--policy {spec!r}: give {', '.join(POLICIES)}, mix:NAME=WEIGHT,... or module:callable")
    if action_repeat != 1:
        raise UserError(f"--action-repeat {action_repeat} applies to the built-in random and push policies only; "
                        "a policy of your own decides how long it holds an action")
    try:
        factory = getattr(importlib.import_module(module), name)
    except ModuleNotFoundError as e:
        raise UserError(f"--policy {spec}: module {e.name!r} cannot be imported") from None
    except AttributeError:
        raise UserError(f"--policy {spec}: module {module!r} has no {name!r}") from None
    except Exception as e:  # noqa: BLE001  (the user's module failed while importing)
        raise UserError(f"--policy {spec}: importing {module!r} raised {type(e).__name__}: {_first_line(e)}") from None
    if not callable(factory):
        raise UserError(f"--policy {spec}: {name!r} is a {type(factory).__name__}, not a callable factory (env, seed) -> policy")
    return factory


def load_policy(spec: str, env, seed: int, action_repeat: int, factory: Callable | None = None) -> Callable:
    """The policy of one episode: a built-in one (policies.py: random, push, expert, a mixture) or
    `module:callable`, a factory called as factory(env, seed) that returns policy(obs, info)."""
    if is_builtin(spec):
        return builtin_policy(spec, env, seed, action_repeat)
    factory = factory or policy_factory(spec, action_repeat)
    try:
        policy = factory(env, seed)
    except Exception as e:  # noqa: BLE001  (the user's factory)
        raise UserError(f"--policy {spec}: {spec}(env, seed={seed}) raised {type(e).__name__}: {_first_line(e)}") from None
    if not callable(policy):
        raise UserError(f"--policy {spec}: {spec}(env, seed) returned a {type(policy).__name__}, not a policy(obs, info) -> action")
    return policy


def record_episode(env, policy: Callable, seed: int, max_steps: int, task: str, spec: str = "random",
                   clip: bool = False) -> Episode:
    """One episode; the policy is the user's code, so what it raises or returns wrong is one line naming it.
    An action outside the action space is refused, or with clip=True clipped and counted (Episode.clipped)."""
    obs, info = env.reset(seed=seed)
    frames, actions, states, rewards, success, done = [], [], [], [], [], []
    space = env.action_space
    low, high = space.low, space.high
    t = clipped = 0
    while True:
        frames.append(image_of(obs, env))
        if "state" in info:
            states.append(np.asarray(info["state"], np.float32))
        at = f"--policy {spec}: at episode seed {seed}, step {t}"
        try:
            raw = policy(obs, info)
        except Exception as e:  # noqa: BLE001  (the user's policy)
            raise UserError(f"{at}, policy(obs, info) raised {type(e).__name__}: {_first_line(e)}") from None
        try:
            action = np.asarray(raw, np.float32)
        except (TypeError, ValueError):
            raise UserError(f"{at}, the policy returned {type(raw).__name__} {raw!r:.80}, not a number array") from None
        if action.size != int(np.prod(space.shape)):
            raise UserError(f"{at}, the policy returned an action of shape {action.shape}; the action space is {space.shape}")
        action = action.reshape(space.shape)
        if not np.isfinite(action).all():
            raise UserError(f"{at}, the policy returned a non-finite action: {action.tolist()}")
        if ((action < low) | (action > high)).any():
            if not clip:
                raise UserError(f"{at}, the action {np.round(action, 4).tolist()} is outside the action space "
                                f"[{low.tolist()}, {high.tolist()}]; fix the policy, or pass --clip-actions to clip and count them")
            clipped += 1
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
                   success=np.asarray(success), done=np.asarray(done), task=task, clipped=clipped)


def check_out(out: Path, opts: CollectOptions) -> None:
    """A new folder, or a collection with the same options and at least as many episodes (more may be
    asked for); never a folder we did not make, and never one shrunk."""
    mine = out / COLLECTION_FILE
    if mine.is_file():
        saved = json.loads(mine.read_text())
        now, default = asdict(opts), asdict(CollectOptions())
        diff = [k for k in now if k != "episodes" and saved.get(k, default[k]) != now[k]]
        if diff:
            raise UserError(f"{out}: collected with other options ({', '.join(f'{k}={saved.get(k)!r}' for k in diff)}); "
                            "rerun with them to resume, or collect into a new folder")
        had = int(saved.get("episodes", 0))
        if opts.episodes < had:
            raise UserError(f"{out}: holds a collection of {had} episodes; --episodes {opts.episodes} would shrink it "
                            f"(pass --episodes {had} or more to resume or extend, or collect into a new folder)")
        return
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{out}: not empty and not a collection (no {COLLECTION_FILE}); collect into a new folder")


def check_options(opts: CollectOptions) -> None:
    if opts.episodes < 1 or opts.action_repeat < 1 or opts.max_steps < 0:
        raise UserError("--episodes and --action-repeat must be >= 1, --max-steps >= 0")
    if opts.seed < 0:
        raise UserError(f"--seed {opts.seed}: give a seed >= 0 (episode e is reset with seed + e)")


def collect(out: Path, opts: CollectOptions, progress: Callable[[int], None] = lambda n=1: None) -> dict:
    """Record opts.episodes episodes into `out` (resuming), then write the LeRobot dataset; returns a summary.
    Everything that can be checked is checked before the first file is written (options, the folder,
    the env, its action space and pixels, the policy's import), so a failed start leaves nothing behind."""
    check_options(opts)
    out = Path(out)
    check_out(out, opts)
    factory = policy_factory(opts.policy, opts.action_repeat)
    env = make_env(opts.env, opts.env_kwargs)
    try:
        box_actions(env, opts.env)
        first = image_of(first_reset(env, opts.env, opts.seed)[0], env)  # an env without pixels stops here, before anything is written
        check_renders_alike(out, first, opts.env, opts.seed)
        load_policy(opts.policy, env, opts.seed, opts.action_repeat, factory)  # a factory that fails does too
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / COLLECTION_FILE, json.dumps(asdict(opts), indent=2))
        (out / STAGING).mkdir(exist_ok=True)
        task = opts.task or env_task(env)
        fps = int(env.metadata.get("render_fps") or 10)
        resumed = 0
        for e in range(opts.episodes):
            path = staged_file(out, e)
            if path.is_file():
                resumed += 1
            else:
                policy = load_policy(opts.policy, env, opts.seed + e, opts.action_repeat, factory)
                record_episode(env, policy, opts.seed + e, opts.max_steps, task, opts.policy, opts.clip_actions).save(path)
            progress(1)
        episodes = [Episode.load(staged_file(out, e)) for e in range(opts.episodes)]
        write_dataset(out, episodes, fps=fps)
    finally:
        env.close()
    return {"episodes": opts.episodes, "resumed": resumed, "frames": sum(len(ep.frames) for ep in episodes),
            "successes": sum(bool(ep.success.any()) for ep in episodes),
            "clipped": sum(int(ep.clipped) for ep in episodes)}
