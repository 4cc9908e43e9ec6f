"""Simulated frames per second: physics plus TinyRenderer plus lossless h264, one process, one run."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from thinkjepa_cache.simulate.dataset import SimOptions, simulate_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--per-scenario", type=int, default=4)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args()
    opts = SimOptions(per_scenario=a.per_scenario, frames=a.frames, size=a.size)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        n = simulate_dataset(Path(tmp) / "sim", opts, workers=a.workers)
        dt = time.perf_counter() - t
    print(f"simulate: {n} trials x {a.frames} frames at {a.size}px in {dt:.2f}s = {n * a.frames / dt:.0f} frames/s "
          f"(workers={a.workers}, rejection draws included)")


if __name__ == "__main__":
    main()
