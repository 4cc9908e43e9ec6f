"""Planning time per control step against candidates x horizon, the predictor's share of it, and the
batched rollout's rate (predicted latent steps per second) against the training step's.

usage: python benchmarks/planning.py [RUN] [--models tiny] [--device cpu]
RUN is a rollout run trained on a LeRobot store; without it a small demo run is made first (8 collected
pusher episodes, the tiny encoders, 2 epochs) in a temporary folder. One observation of the pusher env
is encoded (timed: the encode part of a control step); then each (samples, horizon) cell times one CEM
search of 2 iterations.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def make_demo_run(folder: Path, device: str = "cpu") -> Path:
    """collect -> build (tiny encoders) -> fit: the README's pusher demo, smaller."""
    folder = Path(folder)
    bin_dir = Path(sys.executable).parent
    steps = [[bin_dir / "thinkjepa-cache", "collect", "--env", "thinkjepa/Pusher-v0", "--episodes", "8", "--max-steps", "24",
              "--action-repeat", "3", "--out", folder / "data"],
             [bin_dir / "thinkjepa-cache", "build", "--dataset", "pusher", "--root", folder / "data", "--models", "tiny",
              "--store", folder / "pusher.zarr", "--device", device, "--no-progress"],
             [bin_dir / "thinkjepa-train", "fit", "--store", folder / "pusher.zarr", "--out", folder / "run", "--epochs", "2",
              "--dim", "32", "--depth", "1", "--heads", "2", "--device", device, "--no-progress"]]
    for cmd in steps:
        subprocess.run([str(c) for c in cmd], check=True, stdout=subprocess.DEVNULL)
    return folder / "run"


def timed_observe(world, obs, info, reps: int = 5) -> float:
    """Seconds per observation encoded (the goal encoded already), the median of `reps`."""
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        world.observe([obs], [], info["goal_image"])
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def creating_each_store():
    """The observation store created for every encode (as before blank_store), not copied."""
    from thinkjepa_cache.build import in_memory

    copied = in_memory.blank_store
    in_memory.blank_store = lambda loc, pipe, models, rows: in_memory.open_or_create(loc, pipe, models, rows, overwrite=True)
    return lambda: setattr(in_memory, "blank_store", copied)


def through_fsspec_memory():
    """The observation stores in fsspec's memory:// (as before process://): every key through a thread."""
    from thinkjepa_cache.build import in_memory

    root = in_memory.ROOT
    in_memory.ROOT = "memory://thinkjepa-observations"
    return lambda: setattr(in_memory, "ROOT", root)


def alternated(today, variant, rounds: int = 5) -> tuple[float, float]:
    """Medians of the seconds `today()` and `variant()` return over `rounds` alternating pairs: the two see
    the same machine load."""
    pairs = np.array([(today(), variant()) for _ in range(rounds)])  # [rounds, 2]
    return float(np.median(pairs[:, 0])), float(np.median(pairs[:, 1]))


def paired_observe(world, obs, info, change) -> tuple[float, float]:
    """(today's, with `change`) seconds per encode; `change()` applies the variant and returns its undo."""
    def variant() -> float:
        undo = change()
        try:
            world.observe([obs], [], info["goal_image"])  # the variant's first encode makes its blank store
            return timed_observe(world, obs, info, reps=1)
        finally:
            undo()

    return alternated(lambda: timed_observe(world, obs, info, reps=1), variant)


def paired_search(world, obs, info, low, high) -> tuple[float, float]:
    """(today's, without the shared prefix) seconds of one CEM search at plan's defaults on the same
    observation."""
    from thinkjepa_train.planning.options import SolverOptions
    from thinkjepa_train.planning.solvers import get_solver

    solver = get_solver("cem", SolverOptions())

    def timed(shared: bool) -> float:
        world.observe([obs], [], info["goal_image"])
        if not shared:  # as before Predictor.prefix: every candidate's context rolled out whole
            world.prefix = None
        t0 = time.perf_counter()
        solver.minimise(world.cost, low, high, torch.Generator().manual_seed(0))
        return time.perf_counter() - t0

    return alternated(lambda: timed(True), lambda: timed(False))


def measure(run_dir: Path, models: str | None, device: str, echo=print) -> dict:
    from thinkjepa_cache.envs.collect import make_env
    from thinkjepa_train.api import load_run
    from thinkjepa_train.training.compute import to_device
    from thinkjepa_train.planning.options import SolverOptions
    from thinkjepa_train.planning.solvers import get_solver
    from thinkjepa_train.planning.worlds import LatentWorld

    run = load_run(run_dir, device=device)
    world = LatentWorld(run, models=models)
    env = make_env("thinkjepa/Pusher-v0")
    world.check_env(env)
    obs, info = env.reset(seed=0)
    world.observe([obs], [], info["goal_image"])  # loads the encoders and encodes the goal: not part of a control step
    encode = timed_observe(world, obs, info)
    pairs = {what: paired_observe(world, obs, info, change) for what, change in
             (("creating the store each time instead of copying a blank one", creating_each_store),
              ("in fsspec's memory:// instead of process://", through_fsspec_memory))}
    block = world.tf * world.f
    low, high = torch.as_tensor(env.action_space.low), torch.as_tensor(env.action_space.high)
    echo(f"device {run.device}; encode (the observation through stage one): {encode:.3f} s per control step")
    for what, (mine, theirs) in pairs.items():
        echo(f"  paired: {mine:.3f} s against {theirs:.3f} s {what} ({theirs / mine:.2f}x)")
    search, whole = paired_search(world, obs, info, low, high)
    echo(f"search at plan's defaults: {search:.3f} s per control step; control step {encode + search:.3f} s")
    echo(f"  paired: {search:.3f} s against {whole:.3f} s rolling out every candidate's whole context instead of "
         f"sharing its observed steps ({whole / search:.2f}x)")
    echo(f"{'samples':>8} {'horizon':>8} {'search s':>9} {'predictor s':>12} {'share':>6} {'latent steps/s':>15}")
    rates, cells = [], []
    for samples in (16, 64, 256, 1024):
        for horizon in (block, 2 * block, 4 * block):
            solver = get_solver("cem", SolverOptions(horizon=horizon, samples=samples, iterations=2, elites=4))
            world.timings = {}
            t0 = time.perf_counter()
            solver.minimise(world.cost, low, high, torch.Generator().manual_seed(0))
            search = time.perf_counter() - t0
            pred = world.timings["predictor"]
            rate = 2 * samples * horizon / world.f / pred
            rates.append(rate)
            cells.append({"samples": samples, "horizon": horizon, "search_s": search, "predictor_s": pred})
            echo(f"{samples:>8} {horizon:>8} {search:>9.3f} {pred:>12.3f} {pred / search:>6.0%} {rate:>15.0f}")
    ds = run.data.dataset("train")
    batch = to_device(torch.utils.data.default_collate([ds[k % len(ds)] for k in range(16)]), run.device)
    model = run.model.train()
    opt = torch.optim.SGD(model.parameters(), lr=0.0)
    t0, reps = time.perf_counter(), 5
    for _ in range(reps):
        out = model(batch)
        out["future_hat"].float().pow(2).mean().backward()
        opt.zero_grad()
    if run.device.type == "cuda":
        torch.cuda.synchronize()
    step = (time.perf_counter() - t0) / reps
    model.eval()
    env.close()
    train_rate = batch["future"].shape[0] * batch["future"].shape[1] / step
    ratio = float(np.median(rates)) / train_rate
    echo(f"training step: {train_rate:.0f} latent steps/s (16 windows, forward + backward)")
    echo(f"batched rollout / training step rate: {ratio:.2f} (median over the cells)")
    return {"encode_s": encode, "cells": cells, "train_rate": train_rate, "rollout_over_train": ratio}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", nargs="?")
    ap.add_argument("--models", default=None)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.run:
        measure(Path(args.run), args.models, args.device)
        return
    with tempfile.TemporaryDirectory(prefix="thinkjepa-bench-plan-") as tmp:
        measure(make_demo_run(Path(tmp), args.device), "tiny", args.device)


if __name__ == "__main__":
    main()
