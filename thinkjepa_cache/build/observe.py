"""Stage one on live observations (the planner's): clips recorded in memory become a store built with a
run's recorded pipeline and models, through the same adapter, sampling and encoders as its training store.

The clips are written as a small LeRobot dataset (the format the run's store was built from), so the
VLM prompt (with the task string), the frame sampling and the encoders are exactly the build's."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from ..datasets import get_adapter
from ..datasets.manifest import validate_rows
from ..formats.lerobot_writer import Episode, write_dataset
from ..formats.pipeline import Pipeline
from ..infra.errors import UserError
from .builder import Models, run_build


def clip_episode(frames: np.ndarray, actions: np.ndarray, state_dim: int, task: str) -> Episode:
    n = len(frames)
    return Episode(frames=frames, action=actions.astype(np.float32),
                   state=np.zeros((n, state_dim), np.float32) if state_dim else None,
                   reward=np.zeros(n, np.float32), success=np.zeros(n, bool), done=np.zeros(n, bool), task=task)


def build_clip_store(pipe: Pipeline, models: Models, clips: list[Episode], fps: int, folder: Path) -> str:
    """A store at folder/clips.zarr with one sample per clip, in order (each clip is one window long)."""
    if pipe.dataset.adapter != "lerobot":
        raise UserError(f"planning encodes observations like the run's store, which the {pipe.dataset.adapter!r} "
                        "adapter built; plan with a run trained on a LeRobot dataset (e.g. one `collect` recorded)")
    pipe = copy.deepcopy(pipe)
    root = Path(folder) / "clips"
    write_dataset(root, clips, fps=fps, camera=pipe.dataset.camera)
    adapter = get_adapter("lerobot")
    adapter.resolve(pipe, root)
    rows = [{**r, "split": "test"} for r in adapter.walk(root)]
    if len(rows) != len(clips):
        raise AssertionError(f"{len(clips)} clips gave {len(rows)} windows")
    out = Path(folder) / "clips.zarr"
    res = run_build(pipe, validate_rows(rows, str(root), root), root, str(out), models, decode_workers=0)
    if res.failed:
        raise UserError(f"encoding the observations failed: {next(iter(res.failed.values()))}")
    return str(out)
