"""Stage one on frames in memory (the planner's observations): the latents and VLM features `build` would
store for them, with a store's recorded protocol (sampling, preprocessing, models, layers, prompt), written
into a store held in this process (`process://`, zarr's MemoryStore), so no file is written and the reader
is the training one.

A clip is one window of frames as a LeRobot dataset recorded by `collect` holds them: each frame is given
back as the dataset's lossless yuv420p video gives it (`video.as_stored`), then sampled, repeated and
encoded by the build's own code (`builder.build_shards`, fed these samples instead of decoded rows)."""

from __future__ import annotations

import itertools
import json

import numpy as np

from ..datasets.sampling import sample_clip
from ..formats.pipeline import Pipeline
from ..formats.video import as_stored
from ..infra.errors import UserError
from ..store import Store, copy, delete, fingerprint
from .builder import Models, build_config, build_shards, open_or_create
from .decode import PreparedSample, sample_prompt

ROOT = "process://thinkjepa-observations"  # where observation stores live (benchmarks/planning.py tries memory://)
_COUNTER = itertools.count()
_BLANKS: dict[str, str] = {}  # a build config's fingerprint -> the blank in-memory store made for it


class Prepared:
    """build_shards' feeder over samples already prepared in memory (in order)."""

    def __init__(self, samples: list[PreparedSample]):
        self.samples = iter(samples)

    def next(self) -> PreparedSample:
        return next(self.samples)

    def close(self) -> None:
        return None


def clip_sample(index: int, frames: np.ndarray, actions: np.ndarray, fps: float, pipe: Pipeline, task: str,
                state_dim: int) -> PreparedSample:
    """One window of frames [W, H, W, 3] uint8 and its actions [W, A] as prepare_sample gives a LeRobot row."""
    s = pipe.sampling
    window = s.past_frames + s.future_frames
    if len(frames) != window or len(actions) != window:
        raise UserError(f"a clip of {len(frames)} frames and {len(actions)} actions; the run's windows are {window}")
    clip = sample_clip(window, s)
    frames = as_stored(frames)
    rep = pipe.vjepa.repeat_frames
    idx = np.concatenate([clip.past, clip.future])
    targets = {"actions": np.asarray(actions, np.float32)[idx]}
    if state_dim:
        targets["state"] = np.zeros((len(idx), state_dim), np.float32)
    row = {"extra": json.dumps({"task": task})}
    return PreparedSample(index, clip, np.repeat(frames[clip.past], rep, axis=0), np.repeat(frames[clip.future], rep, axis=0),
                          frames[clip.vlm], float(fps), window, targets, sample_prompt(row, pipe))


def check_encodable(pipe: Pipeline | None, where) -> None:
    """Observations can be encoded as `pipe` built its store: a LeRobot store, one sampled frame per step
    (the planner executes one action per latent step). `where` names the run in the message."""
    if pipe is None or pipe.dataset.adapter != "lerobot":
        raise UserError(f"{where}: its store was not built from a LeRobot dataset, so live observations cannot "
                        "be encoded with its protocol; plan with a run trained on collected episodes")
    if pipe.sampling.dense_stride != 1:
        raise UserError(f"{where}: its store samples every {pipe.sampling.dense_stride}th frame (a frame skip); "
                        "the planner executes one action per latent step, so plan with a run whose store has "
                        "sampling.dense_stride = 1")


def encode_clips(pipe: Pipeline, models: Models, clips: list[np.ndarray], actions: list[np.ndarray], fps: float,
                 task: str = "", vlm: bool = True) -> str:
    """An in-memory store (its location) with one sample per clip, in order; `drop` it when done. vlm False:
    the VLM is not run and its arrays stay empty, for a reader that reads no VLM features (the planner of a
    `conditioning none` run): most of an encode's time is the VLM generating its thinking tokens."""
    check_encodable(pipe, "the observations' pipeline")
    samples = [clip_sample(i, c, a, fps, pipe, task, pipe.dataset.state_dim) for i, (c, a) in enumerate(zip(clips, actions))]
    rows = [{"sample_id": f"clip_{i:03d}", "split": "test", "video": "", "label": -1, "annotation": ""}
            for i in range(len(samples))]
    loc = f"{ROOT}/{next(_COUNTER)}.zarr"
    store = blank_store(loc, pipe, models, rows)
    build_shards(store, pipe, rows, None, models, list(range(store.num_shards)), 0, lambda n=1: None, lambda: None,
                 feeder=Prepared(samples), vlm=vlm)
    failed = store.failures()
    if failed:
        drop(loc)
        raise UserError(f"encoding the observations failed: {next(iter(failed.values()))}")
    return loc


def blank_store(loc: str, pipe: Pipeline, models: Models, rows: list[dict]) -> Store:
    """A new store at `loc` with no sample written: a copy of the blank one made for the same build config at
    its first encode (creating allocates every array one by one: copying makes the planner's encode 1.2-1.3x
    faster, benchmarks/planning.py)."""
    key = fingerprint(build_config(pipe, models, rows))
    if key not in _BLANKS:
        blank = f"{ROOT}/blank-{next(_COUNTER)}.zarr"
        open_or_create(blank, pipe, models, rows, overwrite=True)
        _BLANKS[key] = blank
    copy(_BLANKS[key], loc)
    return Store.open(loc, mode="r+")


def drop(loc: str) -> None:
    """Free an in-memory store."""
    delete(loc)
