"""Every benchmark in one run, printed as a markdown table (paste into docs/benchmarks.md).

Figures: simulate frames/s; decode frames/s against bare PyAV; build throughput against models
alone; bytes on disk per sample against raw float16 and one compressed .npz per sample; random-read
samples/s against .npz files; store-fed training against in-memory; train steps/s; peak memory of a
build of 8 and of 64 samples. Each is measured in this run. `--quick` skips the slow ones.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))


def decode_vs_pyav(tmp: Path) -> dict:
    """All frames of a 150-frame 256x256 h264 clip (Physion-like length): our reader vs a bare PyAV loop."""
    import av

    from thinkjepa_cache.formats.video import read_frames, write_mp4

    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (1, 256, 256, 3), dtype=np.uint8)
    frames = np.clip(base.astype(np.int16) + np.arange(150)[:, None, None, None] % 40, 0, 255).astype(np.uint8)
    path = tmp / "clip.mp4"
    write_mp4(path, frames, 30)
    best = {"ours": 0.0, "pyav": 0.0}
    for _ in range(3):
        t = time.perf_counter()
        read_frames(path, np.arange(150))
        best["ours"] = max(best["ours"], 150 / (time.perf_counter() - t))
        t = time.perf_counter()
        with av.open(str(path)) as c:
            n = sum(1 for f in c.decode(video=0) if f.to_ndarray(format="rgb24") is not None)
        best["pyav"] = max(best["pyav"], n / (time.perf_counter() - t))
    return {**best, "ratio": best["ours"] / best["pyav"]}


def storage(store_path: Path, tmp: Path, reads: int = 40) -> dict:
    """Bytes per sample (store vs raw float16 vs one savez_compressed float16 .npz per sample) and random reads."""
    from thinkjepa_cache.store import Store

    st = Store.open(store_path)
    big = ["vjepa/past", "vjepa/future", "vlm/enc", "vlm/ar"]
    n = st.num_samples
    store_bytes = sum(f.stat().st_size for f in store_path.rglob("*") if f.is_file())
    raw16 = sum(int(np.prod(st.shape(k))) * 2 for k in big)
    npz_dir = tmp / "npz"
    npz_dir.mkdir()
    for i in range(n):
        np.savez_compressed(npz_dir / f"{i}.npz", **{k.replace("/", "_"): st.read(k, i).astype(np.float16) for k in big})
    npz_bytes = sum(f.stat().st_size for f in npz_dir.iterdir())
    rng = np.random.default_rng(0)
    order = rng.integers(0, n, reads)
    t = time.perf_counter()
    for i in order:
        for k in big:
            st.read(k, int(i))
    store_rate = reads / (time.perf_counter() - t)
    t = time.perf_counter()
    for i in order:
        with np.load(npz_dir / f"{i}.npz") as z:
            for k in z.files:
                z[k].astype(np.float32)
    npz_rate = reads / (time.perf_counter() - t)
    return {"store_per_sample": store_bytes / n, "raw16_per_sample": raw16 / n, "npz_per_sample": npz_bytes / n,
            "store_reads_per_s": store_rate, "npz_reads_per_s": npz_rate}


def build_peak_memory(tmp: Path, samples: int) -> float:
    """Peak RSS (GiB) of a tiny build of `samples` simulated clips, in a fresh process."""
    root = tmp / f"sim{samples}"
    subprocess.run([sys.executable, "-m", "thinkjepa_cache", "simulate", "--out", str(root), "--per-scenario",
                    str(-(-samples // 6)), "--no-progress"], check=True, capture_output=True)
    probe = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, capture_output=True); "
             "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", probe, sys.executable, "-m", "thinkjepa_cache", "build", "--dataset",
                          "physion-sim", "--root", str(root), "--store", str(tmp / f"b{samples}.zarr"), "--limit",
                          str(samples), "--no-progress"], check=True, capture_output=True, text=True)
    return int(out.stdout.strip()) / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="skip the bench-size build and the paper train step")
    a = ap.parse_args()
    import torch

    import build_throughput
    import simulate_fps
    import train_throughput

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sim = simulate_fps.measure(per_scenario=2)
        rows.append(("simulate (pybullet + TinyRenderer + lossless h264, 64 px, 1 process)", f"{sim['frames_per_s']:.0f} frames/s"))
        d = decode_vs_pyav(tmp)
        rows.append(("decode 150 frames 256 px: ours / bare PyAV", f"{d['ours']:.0f} / {d['pyav']:.0f} frames/s = {d['ratio']:.2f}"))
        if not a.quick:
            b = build_throughput.measure(per_scenario=2, keep=tmp / "bench.zarr")
            rows.append(("build / models alone (bench models: V-JEPA width 1024, Qwen width 2048 x 28 layers)",
                         f"{b['build_clips_per_s']:.2f} / {b['models_clips_per_s']:.2f} clips/s = {b['ratio']:.2f}"))
            s = storage(tmp / "bench.zarr", tmp)
            rows.append(("bytes on disk per sample: store / raw float16 / .npz (float16, compressed)",
                         f"{s['store_per_sample'] / 1e6:.2f} / {s['raw16_per_sample'] / 1e6:.2f} / {s['npz_per_sample'] / 1e6:.2f} MB"
                         f" = {s['store_per_sample'] / s['raw16_per_sample']:.2f} of raw, {s['store_per_sample'] / s['npz_per_sample']:.2f} of .npz"))
            rows.append(("random sample reads: store / .npz per sample",
                         f"{s['store_reads_per_s']:.1f} / {s['npz_reads_per_s']:.1f} samples/s = {s['store_reads_per_s'] / s['npz_reads_per_s']:.2f}"))
        t = train_throughput.measure(samples=48, workers=1, rounds=3, paper_steps=0 if a.quick else 1)
        rows.append(("training: store-fed / in-memory (predictor 384/12/6, 1 loader worker)",
                     f"{t['store_fed_samples_per_s']:.2f} / {t['in_memory_samples_per_s']:.2f} samples/s = {t['ratio']:.2f}"))
        if not a.quick:
            rows.append(("train steps/s, paper predictor (384/12/6, film, 16+16 steps x 256 patches, batch 1)",
                         f"{t['paper_steps_per_s']:.3f} steps/s"))
        m8, m64 = build_peak_memory(tmp, 8), build_peak_memory(tmp, 64)
        rows.append(("peak memory of a tiny build: 8 / 64 samples", f"{m8:.2f} / {m64:.2f} GiB = {m64 / m8:.2f}"))
    print(f"benchmarks, {dt.date.today().isoformat()}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads)\n")
    print("| figure | measured |")
    print("| --- | --- |")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
