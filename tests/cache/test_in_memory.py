"""The planner's encode in memory (thinkjepa_cache/build/in_memory.py) is the store round trip without the
files: frames of the pusher, encoded in memory, equal what writing them as a LeRobot dataset (as `collect`
does) and building it with the pusher pipeline stores, array for array; and nothing is written to disk."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from thinkjepa_cache.build.builder import Models, run_build
from thinkjepa_cache.build.in_memory import drop, encode_clips
from thinkjepa_cache.datasets import get_adapter, resolve_pipeline
from thinkjepa_cache.datasets.manifest import validate_rows
from thinkjepa_cache.encoders.resolve import resolve_models
from thinkjepa_cache.envs.collect import make_env, record_episode
from thinkjepa_cache.envs.policies import builtin_policy
from thinkjepa_cache.formats.lerobot_writer import Episode, write_dataset
from thinkjepa_cache.store import Store

pytestmark = pytest.mark.integration


def window_of(seed: int, pipe) -> Episode:
    """The first window of a pusher episode with random pushes (the first seed from `seed` that lasts one)."""
    n = pipe.sampling.past_frames + pipe.sampling.future_frames
    env = make_env("thinkjepa/Pusher-v0")
    try:
        while len((ep := record_episode(env, builtin_policy("push", env, seed), seed, n, "push the box")).action) < n:
            seed += 100
    finally:
        env.close()
    return Episode(ep.frames[:n], ep.action[:n], np.zeros((n, 5), np.float32), ep.reward[:n], ep.success[:n],
                   ep.done[:n], ep.task)


def test_the_in_memory_encode_equals_the_store_round_trip(tmp_path):
    pipe = resolve_pipeline("pusher")
    clips = [window_of(s, pipe) for s in (11, 12)]
    root = tmp_path / "clips"
    write_dataset(root, clips, fps=10)
    adapter = get_adapter("lerobot")
    adapter.resolve(pipe, root)
    rows = [{**r, "split": "test"} for r in adapter.walk(root)]
    models = Models(resolve_models(pipe, "tiny"), pipe, torch.device("cpu"), torch.float32)
    ref = run_build(pipe, validate_rows(rows, str(root), root), root, str(tmp_path / "ref.zarr"), models, decode_workers=0)
    assert ref.committed == 2 and not ref.failed
    before = set(os.listdir(tmp_path))
    loc = encode_clips(pipe, models, [c.frames for c in clips], [c.action for c in clips], 10, clips[0].task)
    assert loc.startswith("memory://") and set(os.listdir(tmp_path)) == before  # no file written
    mem, disk = Store.open(loc), Store.open(str(tmp_path / "ref.zarr"))
    try:
        names = [n for n in disk.schema() if n not in ("targets/state",)]  # the planner knows no true state
        for name in names:
            a, b = mem.read(name, slice(0, 2)), disk.read(name, slice(0, 2))
            assert np.array_equal(a, b), name
        assert list(mem.strings("text")) == list(disk.strings("text"))  # the VLM generated the same thinking tokens
    finally:
        drop(loc)
    with pytest.raises(Exception):
        Store.open(loc)
