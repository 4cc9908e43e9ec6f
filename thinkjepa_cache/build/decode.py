"""Per-sample CPU work of a build, run ahead in worker processes: sample indices, decode, targets.

Imports no torch, so spawned decode workers start fast. A failure comes back as a reason string
naming the sample and file; it is recorded in the store and the build goes on.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..datasets import get_adapter
from ..datasets.sampling import SampledClip, sample_clip
from ..formats.pipeline import Pipeline
from ..infra.errors import SampleError


@dataclass
class PreparedSample:
    """Raw uint8 frames of one sample's three views, their indices, targets and metadata."""

    index: int
    clip: SampledClip
    past: np.ndarray  # [Tp * repeat, H, W, 3] uint8
    future: np.ndarray  # [Tf * repeat, H, W, 3] uint8
    vlm: np.ndarray  # [Nu, H, W, 3] uint8, observed frames only
    fps: float
    num_frames: int
    targets: dict[str, np.ndarray]
    prompt: str | None = None  # the VLM prompt when vlm.prompt_context adds per-sample text, else None


def sample_prompt(row: dict, pipe: Pipeline) -> str | None:
    """The pipeline's prompt followed by the manifest's per-sample text when `vlm.prompt_context` names
    a key of the row's `extra` (EgoDex: "description"); None (the pipeline's prompt) otherwise."""
    key = pipe.vlm.prompt_context
    if not key:
        return None
    text = json.loads(row.get("extra") or "{}").get(key, "")
    return f"{pipe.vlm.prompt} {text}".strip() if text else None


def prepare_sample(index: int, row: dict, root: str, pipe: Pipeline) -> PreparedSample | tuple[int, str]:
    """Everything the models need for one manifest row, or (index, reason) when the sample fails."""
    adapter = get_adapter(pipe.dataset.adapter)
    root_p = Path(root)
    try:
        n, fps = adapter.num_frames(row, root_p)
        if not fps or fps <= 0:
            raise SampleError("video has no frame rate; VLM timestamps need one")
        clip = sample_clip(n, pipe.sampling)
        # Decode the union once; split after. Only frames < boundary reach past and vlm.
        wanted = np.unique(np.concatenate([clip.past, clip.future, clip.vlm]))
        frames = adapter.frames(row, root_p, wanted)
        pos = {int(f): k for k, f in enumerate(wanted)}
        take = lambda idx: frames[[pos[int(i)] for i in idx]]  # noqa: E731
        rep = pipe.vjepa.repeat_frames  # each dense frame fed `rep` times (single-frame tubelets)
        past, future = np.repeat(take(clip.past), rep, axis=0), np.repeat(take(clip.future), rep, axis=0)
        targets = adapter.targets(row, root_p, clip, pipe)
        return PreparedSample(index, clip, past, future, take(clip.vlm), fps, n, targets, sample_prompt(row, pipe))
    except SampleError as e:
        return index, f"{row['sample_id']}: {e}"
