"""A rollout run's prediction error against persistence along env episodes whose actions come from a
chosen source (a data policy, i.i.d. random, saturated random), observed through the planner's own encode
path (LatentWorld.observe): which actions the predictor knows, apart from what the planner picks.

usage: python benchmarks/closed_loop_actions.py RUN [--source push near random random4 sign]
           [--episodes 4] [--steps 15] [--models tiny]
A source is a built-in `collect` policy (random4: random held 4 steps) or `sign` (each action at a corner
of the box, drawn i.i.d., as a saturated planner's are). For each control step t the run predicts the
next 8 steps from the observed context and the actions the source then takes; printed per source: the
one-step L1 error / persistence's (the observed latent at t) over the first 3 steps (the first frame held
still as context) and after them, and the ratio per predicted step.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def episode_actions(env, source: str, seed: int, steps: int):
    """The frames and actions of one seeded episode driven by `source`."""
    from thinkjepa_cache.envs.collect import image_of
    from thinkjepa_cache.envs.policies import builtin_policy

    obs, info = env.reset(seed=seed)
    goal = info["goal_image"]
    rng = np.random.default_rng(seed)
    space = env.action_space
    policy = None
    if source != "sign":
        name, repeat = (source[:6], int(source[6:])) if source.startswith("random") and source[6:] else (source, 1)
        policy = builtin_policy(name, env, seed, action_repeat=repeat)
    frames, actions = [image_of(obs, env)], []
    for _ in range(steps):
        a = policy(obs, info) if policy else np.where(rng.random(space.shape) < 0.5, space.low, space.high)
        obs, _, _, _, info = env.step(np.asarray(a, space.dtype))
        frames.append(image_of(obs, env))
        actions.append(np.asarray(a, np.float32))
    return frames, actions, goal


def measure(run, source: str, episodes: int, steps: int, models: str) -> dict:
    from thinkjepa_cache.envs.collect import make_env

    env = make_env("thinkjepa/Pusher-v0")
    world = run.planner(env.action_space.low, env.action_space.high, models=models).world
    world.check_env(env)
    h = world.tf * world.f
    early, late, per_step = ([], []), ([], []), np.zeros((2, h))
    for seed in range(episodes):
        frames, actions, goal = episode_actions(env, source, seed, steps + h)
        seen, predicted = [], []
        for t in range(steps + 1):
            world.observe(frames[:t + 1], actions[:t], goal)
            seen.append(world.context["past"][-1].numpy())  # [P, D]
            with torch.no_grad():
                predicted.append(world.predict(torch.from_numpy(np.stack(actions[t:t + h]))[None])[0].numpy())  # [S, P, D]
        for t in range(steps):
            into = early if t < world.tp - 1 else late
            into[0].append(np.abs(predicted[t][0] - seen[t + 1]).mean())
            into[1].append(np.abs(seen[t] - seen[t + 1]).mean())
            for k in range(min(h, steps - t)):
                per_step[0, k] += np.abs(predicted[t][k] - seen[t + k + 1]).mean()
                per_step[1, k] += np.abs(seen[t] - seen[t + k + 1]).mean()
    env.close()
    ratio = lambda pair: float(np.mean(pair[0]) / np.mean(pair[1]))  # noqa: E731
    return {"source": source, "early": ratio(early), "late": ratio(late), "late_model": float(np.mean(late[0])),
            "late_persistence": float(np.mean(late[1])), "per_step": (per_step[0] / per_step[1]).tolist()}


def main() -> None:
    from thinkjepa_train.api import load_run

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--source", nargs="+", default=["push", "near", "random", "random4", "sign"])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--models", default="tiny")
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = load_run(args.run)
    print(f"{args.run}: one-step error / persistence's, seeds 0-{args.episodes - 1}, {args.steps} control steps each")
    print(f"{'source':>8} {'first 3 steps':>14} {'after':>7} {'model / persistence after':>27}  per predicted step")
    for source in args.source:
        r = measure(run, source, args.episodes, args.steps, args.models)
        print(f"{source:>8} {r['early']:>14.2f} {r['late']:>7.2f} {r['late_model']:>13.4f} / {r['late_persistence']:.4f}  "
              + " ".join(f"{x:.2f}" for x in r["per_step"]), flush=True)


if __name__ == "__main__":
    main()
