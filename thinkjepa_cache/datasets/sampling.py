"""Dual-temporal sampling (paper Eqs. 1-2): dense V-JEPA windows and uniform VLM frames, as raw indices.

The observation boundary b splits a clip: past indices and VLM indices are all < b, future ones >= b.
That invariant is what keeps the VLM and the past latents from seeing the future; it is checked here
and recorded in the store (frames/*) as the audit trail.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..formats.pipeline import SamplingSection
from ..infra.errors import SampleError


def uniform_indices(n: int, count: int) -> np.ndarray:
    """Paper Eq. 1, 0-based: s_i = floor(1 + (i-1)(n-1)/(count-1)) - 1 for i = 1..count over n frames."""
    if count < 2:
        raise ValueError("uniform sampling needs at least 2 frames")
    i = np.arange(1, count + 1, dtype=np.int64)
    return (1 + ((i - 1) * (n - 1)) // (count - 1)) - 1  # integer floor, exact for any n


@dataclass(frozen=True)
class SampledClip:
    """Raw frame indices of one sample; `boundary` is the first unobserved frame."""

    boundary: int
    past: np.ndarray  # [past_frames] dense, all < boundary
    future: np.ndarray  # [future_frames] dense, all >= boundary
    vlm: np.ndarray  # [vlm_frames] uniform over observed frames, all < boundary

    def check(self) -> None:
        if self.past.max() >= self.boundary or self.vlm.max() >= self.boundary or self.future.min() < self.boundary:
            raise AssertionError(f"leakage: sampling crosses the observation boundary {self.boundary}")


def sample_clip(num_frames: int, s: SamplingSection) -> SampledClip:
    """Indices for a clip of `num_frames` frames; a clip too short for the pipeline is a SampleError."""
    if s.mode == "episode":
        total = s.past_frames + s.future_frames
        if num_frames < total:
            raise SampleError(f"clip has {num_frames} frames, the pipeline needs {total} (sampling.past_frames + future_frames)")
        clip = uniform_indices(num_frames, total)
        past, future = clip[: s.past_frames], clip[s.past_frames:]
        boundary = int(past[-1]) + 1
        vlm = uniform_indices(boundary, s.vlm_frames) if boundary >= s.vlm_frames else None
    else:
        boundary = s.observed_frames if s.observed_frames > 0 else int(np.floor(num_frames * s.observation_ratio))
        past = boundary - s.dense_stride * np.arange(s.past_frames, 0, -1, dtype=np.int64)
        future = boundary + s.dense_stride * np.arange(s.future_frames, dtype=np.int64)
        if past[0] < 0 or future[-1] >= num_frames:
            need = s.dense_stride * (s.past_frames + s.future_frames)
            raise SampleError(
                f"clip has {num_frames} frames (boundary {boundary}); the dense windows need {s.past_frames}+"
                f"{s.future_frames} frames at stride {s.dense_stride} (about {need} frames around the boundary)")
        vlm = uniform_indices(boundary, s.vlm_frames) if boundary >= s.vlm_frames else None
    if vlm is None:
        raise SampleError(f"only {boundary} observed frames, fewer than sampling.vlm_frames={s.vlm_frames}")
    clip = SampledClip(boundary=boundary, past=past, future=future, vlm=vlm)
    clip.check()
    return clip
