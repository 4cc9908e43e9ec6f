"""A Physion-layout diagnostic dataset whose label only the VLM can see.

Each trial is a clip of label-independent moving blobs; in a positive trial, a bright square is drawn
on the frames that the VLM samples (paper Eq. 1) but that neither dense V-JEPA window covers. A
guided predictor can therefore beat chance only through the VLM features: this is the end-to-end
check that guidance carries what the VLM sees (tests/train/test_guidance.py, benchmarks/guidance_init.py).
The cue frames come from the pipeline's own sampling, so the dataset follows the pipeline.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..formats.pipeline import SamplingSection
from ..formats.video import write_mp4
from .sampling import sample_clip

SCENARIO = "Cue"


def cue_frames(frames: int, sampling: SamplingSection) -> np.ndarray:
    """Frames the VLM samples that no dense window (past or future) covers; an error if there are none."""
    clip = sample_clip(frames, sampling)
    dense_lo = int(clip.past.min())
    only_vlm = clip.vlm[clip.vlm < dense_lo]
    if len(only_vlm) == 0:
        raise ValueError(f"with {frames} frames every VLM frame lies inside the dense window; use longer clips")
    return only_vlm


def blob_clip(rng: np.random.Generator, frames: int, size: int, blobs: int = 3) -> np.ndarray:
    """[T, H, W, 3] uint8: coloured discs moving at constant velocity over a dark background."""
    yy, xx = np.mgrid[0:size, 0:size]
    out = np.full((frames, size, size, 3), 30, np.uint8)
    for _ in range(blobs):
        pos = rng.uniform(0.2, 0.8, 2) * size
        vel = rng.uniform(-1.0, 1.0, 2) * size / frames
        radius = rng.uniform(0.06, 0.12) * size
        color = rng.integers(60, 200, 3)
        for t in range(frames):
            cy, cx = pos + vel * t
            out[t][(yy - cy) ** 2 + (xx - cx) ** 2 < radius ** 2] = color
    return out


def write_cue_dataset(out: Path, sampling: SamplingSection, trials: int = 64, frames: int = 48, size: int = 64,
                      fps: int = 30, seed: int = 0) -> dict[str, bool]:
    """Write `trials` clips (alternating labels) under out/Cue/mp4s-redyellow/ and out/labels.csv."""
    out = Path(out)
    (out / SCENARIO / "mp4s-redyellow").mkdir(parents=True, exist_ok=True)
    marked = cue_frames(frames, sampling)
    labels: dict[str, bool] = {}
    for i in range(trials):
        rng = np.random.default_rng([seed, i])
        clip = blob_clip(rng, frames, size)
        positive = i % 2 == 0
        if positive:
            q = size // 4
            clip[marked, :q * 2, :q * 2] = 255  # a white square over the top-left quarter
        name = f"cue_{i:04d}"
        write_mp4(out / SCENARIO / "mp4s-redyellow" / f"{name}.mp4", clip, fps, lossless=True)
        labels[name] = positive
    with open(out / "labels.csv", "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["", "ground truth outcome"])
        for name in sorted(labels):
            w.writerow([name, "True" if labels[name] else "False"])
    return labels
