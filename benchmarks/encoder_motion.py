"""Which tiny V-JEPA carries the pusher's motion? The measurement behind docs/planning.md's "What carries motion".

Records push-policy episodes of our pusher in process (64 steps each, not ended at the goal), encodes them
with tiny V-JEPA 2 variants the way the pusher pipeline does (each frame fed twice: one latent step per
frame, 8 per window), and fits dynamics_probe.py's per-patch probe on the first 80% of the episodes:
z[t+1] - z[t] from z[t], the patch's position and the true state change (or the actions), scored on the
rest against persistence and against the same probe with its input shuffled across windows.

    python benchmarks/encoder_motion.py [--episodes 200] [--epochs 100] [--models 64/16/0 64/16/4]
    python benchmarks/encoder_motion.py --env pusht --frame-skip 5 --steps 40 --models 64/16/4 96/16/4 64/8/2

`--env pusht`: gym-pusht's PushT (thinkjepa/PushT-v0, 96x96 frames, target-position actions) under the
`mix:push=0.5,random=0.5` data policy. Each model is CROP/PATCH/SIGMA: the tiny V-JEPA 2 at that crop and
patch size with its patch filters low-passed by SIGMA pixels (64/16/4 is the shipped one).

Prints one row per (model, input): probe / persistence in latent FD (below 1: predictable) and shuffled /
own (above 1: the input's information, not the latents' alone), the probe's train-split ratio (close
to the test's: the probe underfits and more epochs would lower both), and probe / persistence in mean
squared error, what the probe is fitted on (below 1 where the FD is not: the probe learns something of
the change, but the change is sparse and uncertain, and the L2 distance favours "nothing changes").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from dynamics_probe import error, fit_probe, shuffled


def record(episodes: int, steps: int = 64, env_name: str = "pusher", frame_skip: int = 1):
    """[E, steps, H, W, 3] frames, [E, steps, 5] states, [E, steps, 2] actions of data-policy episodes."""
    from thinkjepa_cache.envs.policies import builtin_policy

    if env_name == "pusht":
        from thinkjepa_cache.envs.pusht import make_pusht

        env, spec = make_pusht(frame_skip=frame_skip), "mix:push=0.5,random=0.5"
    else:
        from thinkjepa_cache.envs.pusher import PusherEnv

        env, spec = PusherEnv(size=64), "push"
    frames, states, actions = [], [], []
    for seed in range(episodes):
        obs, info = env.reset(seed=seed)
        policy = builtin_policy(spec, env, seed)
        f, s, a = [obs], [info["state"]], []
        for _ in range(steps):
            act = policy(obs, info)
            obs, _, _, _, info = env.step(act)
            f.append(obs)
            s.append(info["state"])
            a.append(act)
        frames.append(np.stack(f[:steps]))
        states.append(np.stack(s[:steps]))
        actions.append(np.stack(a))
    env.close()
    return np.stack(frames), np.stack(states), np.stack(actions)


@torch.inference_mode()
def encode(frames: np.ndarray, crop: int, patch: int, sigma: float) -> np.ndarray:
    """[E, T, H, W, 3] -> [E, T/8, 8, P, D]: windows of 8 frames, each fed twice (the pusher pipeline's
    repeat_frames = 2), through encoders/tiny.py's tiny V-JEPA 2 at that crop and patch size with patch filters
    low-passed by `sigma` (0: i.i.d.)."""
    from thinkjepa_cache.encoders.tiny import tiny_vjepa
    from thinkjepa_cache.formats.preprocess import vjepa_pixels

    model = tiny_vjepa(sigma, crop, patch).eval()
    t = frames.shape[1]
    windows = t // 8
    out = []
    for ep in frames:
        x = torch.from_numpy(ep[: windows * 8]).reshape(windows, 8, *ep.shape[1:]).repeat_interleave(2, 1)
        z = model(pixel_values_videos=vjepa_pixels(x, crop), skip_predictor=True).last_hidden_state
        out.append(z.reshape(windows, 8, -1, z.shape[-1]).numpy())  # [windows, 8, P, D]
    return np.stack(out)


def transitions(z, states, actions, rows):
    """z[t], dz, {state: [s, ds], action: a} over the consecutive steps of each window of episodes `rows`."""
    e, w = len(z[rows]), z.shape[1]
    zz = z[rows].reshape(e * w, 8, *z.shape[3:])  # [n, 8, P, D]
    s = states[rows][:, : w * 8].reshape(e * w, 8, -1)
    a = actions[rows][:, : w * 8].reshape(e * w, 8, -1)[:, :-1]  # the action from step t to t+1
    n = len(zz)
    zt, dz = zz[:, :-1].reshape(n * 7, *zz.shape[2:]), np.diff(zz, axis=1).reshape(n * 7, *zz.shape[2:])
    inputs = {"state": np.concatenate([s[:, :-1], np.diff(s, axis=1)], -1).reshape(n * 7, -1),
              "action": a.reshape(n * 7, -1)}
    return zt.astype(np.float32), dz.astype(np.float32), inputs, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--steps", type=int, default=64, help="steps per episode")
    ap.add_argument("--env", choices=["pusher", "pusht"], default="pusher")
    ap.add_argument("--frame-skip", type=int, default=1, help="PushT's frame_skip")
    ap.add_argument("--models", nargs="+", default=["64/16/0", "64/16/4"], help="CROP/PATCH/SIGMA per tiny V-JEPA")
    args = ap.parse_args()
    torch.set_num_threads(1)
    frames, states, actions = record(args.episodes, args.steps, args.env, args.frame_skip)
    train, test = slice(0, int(0.8 * args.episodes)), slice(int(0.8 * args.episodes), args.episodes)
    print(f"{'model':>9} {'input':<7} {'n train':>8} {'persistence':>12} {'probe/pers':>10} {'shuf/own':>9} {'train':>6} {'mse':>6}")
    for spec in args.models:
        crop, patch, sigma = (float(v) for v in spec.split("/"))
        z = encode(frames, int(crop), int(patch), sigma)
        ztr, dztr, xtr, ntr = transitions(z, states, actions, train)
        zte, dzte, xte, nte = transitions(z, states, actions, test)
        persistence = float(np.linalg.norm(dzte, axis=-1).mean())
        for name in ("state", "action"):
            probe = fit_probe(ztr, dztr, xtr[name], args.epochs)
            own = error(probe, zte, dzte, xte[name])
            on_train = error(probe, ztr, dztr, xtr[name]) / float(np.linalg.norm(dztr, axis=-1).mean())
            shuf = error(fit_probe(ztr, dztr, shuffled(xtr[name], ntr), args.epochs), zte, dzte, shuffled(xte[name], nte))
            mse = error(probe, zte, dzte, xte[name], squared=True) / float(np.square(dzte).mean())
            print(f"{spec:>9} {name:<7} {len(ztr):>8} {persistence:>12.4f} {own / persistence:>10.3f} "
                  f"{shuf / own:>9.3f} {on_train:>6.3f} {mse:>6.3f}", flush=True)


if __name__ == "__main__":
    main()
