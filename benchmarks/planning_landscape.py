"""How well a distance to the goal image tracks the true box-goal distance in the pusher, per representation:
the tiny V-JEPA encoder's latents (random weights: what the tests and the README's demo plan with), raw
pixels, two masks of the pixels (the red box only; the blue pusher only), and the distance between the red
box's pixel centroids (what an encoder that localised the box would give). A planner can only descend a
cost whose distance tracks the true one; this prints Pearson's r for each over random-policy episodes, over
every observation and over those within the planning range (the box within 0.15 m of its goal, where the
pusher's episodes start).

usage: python benchmarks/planning_landscape.py [--episodes 8] [--steps 30]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def masks(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[H, W, 3] uint8 -> the red box's and the blue pusher's pixel masks (float)."""
    r, g, b = (img[..., k].astype(np.int32) for k in range(3))
    return ((r > 150) & (g < 110) & (b < 110)).astype(np.float32), ((b > 150) & (r < 110)).astype(np.float32)


def centroid_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Pixels between two masks' centroids (nan where the box is hidden)."""
    if not a.any() or not b.any():
        return float("nan")
    return float(np.hypot(*(np.argwhere(a).mean(0) - np.argwhere(b).mean(0))))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    from thinkjepa_cache.envs.collect import make_env
    from thinkjepa_cache.encoders.tiny import make_tiny_models
    from thinkjepa_cache.encoders.vjepa import VJEPAEncoder

    vjepa_dir, _ = make_tiny_models()
    enc = VJEPAEncoder(str(vjepa_dir), torch.device("cpu"), torch.float32)
    env = make_env("thinkjepa/Pusher-v0")
    rows = []  # (true, latent, pixels, box mask, pusher mask, box centroid)

    def latent(frames: list[np.ndarray]) -> np.ndarray:
        clip = np.stack(frames[-enc.tubelet:] if len(frames) >= enc.tubelet else [frames[0]] * enc.tubelet)
        return enc.encode(torch.from_numpy(clip)[None])[0, -1].numpy()  # [P, D]: the last tubelet's latent

    for e in range(args.episodes):
        obs, info = env.reset(seed=1000 + e)
        goal = info["goal_image"]
        goal_latent, (goal_box, goal_pusher) = latent([goal] * enc.tubelet), masks(goal)
        rng = np.random.default_rng(e)
        frames, action = [obs], rng.uniform(-1, 1, 2)
        for t in range(args.steps):
            box, pusher = masks(frames[-1])
            rows.append((env.unwrapped.goal_distance_now(), float(np.abs(latent(frames) - goal_latent).mean()),
                         float(np.abs(frames[-1].astype(np.float32) - goal).mean()), float(np.abs(box - goal_box).mean()),
                         float(np.abs(pusher - goal_pusher).mean()), centroid_distance(box, goal_box)))
            if t % 3 == 0:
                action = rng.uniform(-1, 1, 2)
            obs, *_ = env.step(action.astype(np.float32))
            frames.append(obs)
    env.close()
    a = np.asarray(rows)
    a = a[np.isfinite(a).all(1)]
    near = a[a[:, 0] <= 0.15]
    print(f"{len(a)} observations over {args.episodes} random-policy episodes; true box-goal distance "
          f"{a[:, 0].min():.3f}-{a[:, 0].max():.3f} m, {len(near)} within 0.15 m")
    print(f"  {'distance to the goal image':<44} {'r, all':>7} {'r, <= 0.15 m':>13}")
    for k, name in enumerate(["tiny V-JEPA latents (random weights), L1", "raw pixels, L1", "red-box mask, L1",
                              "blue-pusher mask, L1", "red-box pixel centroids, Euclidean"], start=1):
        print(f"  {name:<44} {np.corrcoef(a[:, 0], a[:, k])[0, 1]:>+7.2f} {np.corrcoef(near[:, 0], near[:, k])[0, 1]:>+13.2f}")


if __name__ == "__main__":
    main()
