"""Planning time per control step against candidates x horizon, the predictor's share of it, and the
batched rollout's rate (predicted latent steps per second) against the training step's.

usage: python benchmarks/planning.py RUN [--models tiny] [--device cpu]
RUN is a rollout run trained on a LeRobot store (e.g. the README's pusher demo). One observation of
the pusher env is encoded once; then each (samples, horizon) cell times one CEM search of 2 iterations.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--models", default=None)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    from thinkjepa_cache.collect import make_env
    from thinkjepa_train.api import load_run
    from thinkjepa_train.loop import to_device
    from thinkjepa_train.planning.options import SolverOptions
    from thinkjepa_train.planning.solvers import get_solver
    from thinkjepa_train.planning.worlds import LatentWorld

    run = load_run(args.run, device=args.device)
    world = LatentWorld(run, models=args.models)
    env = make_env("thinkjepa/Pusher-v0")
    world.check_env(env)
    obs, info = env.reset(seed=0)
    world.observe([obs], [], info["goal_image"])  # loads the encoders: not part of a control step
    t0 = time.perf_counter()
    world.observe([obs], [], info["goal_image"])
    encode = time.perf_counter() - t0
    block = world.tf * world.f
    low, high = torch.as_tensor(env.action_space.low), torch.as_tensor(env.action_space.high)
    print(f"encode (observation + goal through stage one): {encode:.3f} s per control step")
    print(f"{'samples':>8} {'horizon':>8} {'search s':>9} {'predictor s':>12} {'share':>6} {'latent steps/s':>15}")
    rates = []
    for samples in (16, 64, 256):
        for horizon in (block, 2 * block, 4 * block):
            solver = get_solver("cem", SolverOptions(horizon=horizon, samples=samples, iterations=2, elites=4))
            world.timings = {}
            t0 = time.perf_counter()
            solver.minimise(world.cost, low, high, torch.Generator().manual_seed(0))
            search = time.perf_counter() - t0
            pred = world.timings["predictor"]
            rate = 2 * samples * horizon / world.f / pred
            rates.append(rate)
            print(f"{samples:>8} {horizon:>8} {search:>9.3f} {pred:>12.3f} {pred / search:>6.0%} {rate:>15.0f}")
    ds = run.data.dataset("train")
    batch = to_device(torch.utils.data.default_collate([ds[k % len(ds)] for k in range(16)]), run.device)
    model = run.model.train()
    opt = torch.optim.SGD(model.parameters(), lr=0.0)
    t0, reps = time.perf_counter(), 5
    for _ in range(reps):
        out = model(batch)
        out["future_hat"].float().pow(2).mean().backward()
        opt.zero_grad()
    step = (time.perf_counter() - t0) / reps
    model.eval()
    steps_per_batch = batch["future"].shape[0] * batch["future"].shape[1]
    print(f"training step: {steps_per_batch / step:.0f} latent steps/s (16 windows, forward + backward)")
    print(f"batched rollout / training step rate: {np.median(rates) / (steps_per_batch / step):.2f} (median over the cells)")
    env.close()


if __name__ == "__main__":
    main()
