"""Simulated frames per second: physics plus TinyRenderer plus lossless h264, one process, one run."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from thinkjepa_cache.simulate.dataset import SimOptions, simulate_dataset


def measure(per_scenario: int = 4, frames: int = 48, size: int = 64, workers: int = 1) -> dict:
    opts = SimOptions(per_scenario=per_scenario, frames=frames, size=size)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        n = simulate_dataset(Path(tmp) / "sim", opts, workers=workers)
        dt = time.perf_counter() - t
    return {"trials": n, "frames": frames, "size": size, "seconds": dt, "frames_per_s": n * frames / dt, "workers": workers}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--per-scenario", type=int, default=4)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args()
    m = measure(a.per_scenario, a.frames, a.size, a.workers)
    print(f"simulate: {m['trials']} trials x {a.frames} frames at {a.size}px in {m['seconds']:.2f}s = "
          f"{m['frames_per_s']:.0f} frames/s (workers={a.workers}, rejection draws included)")


if __name__ == "__main__":
    main()
