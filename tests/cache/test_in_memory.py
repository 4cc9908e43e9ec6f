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
    assert loc.startswith("process://") and set(os.listdir(tmp_path)) == before  # no file written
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
    # again, the clips swapped: the blank store made by the first encode is copied, and nothing of the first
    # encode's samples is left in the second's
    again = encode_clips(pipe, models, [c.frames for c in clips[::-1]], [c.action for c in clips[::-1]], 10, clips[0].task)
    mem = Store.open(again)
    try:
        for name in names:
            assert np.array_equal(mem.read(name, slice(0, 2)), disk.read(name, slice(0, 2))[::-1]), name
    finally:
        drop(again)


def test_an_encode_without_the_vlm_never_runs_it_and_stores_the_same_latents(tmp_path, monkeypatch):
    """vlm=False (the planner of a run that reads no VLM features): the V-JEPA latents, targets and frame
    indices are those of the full encode, the VLM is never called, its lengths are 0."""
    pipe = resolve_pipeline("pusher")
    clip = window_of(11, pipe)
    write_dataset(tmp_path / "clip", [clip], fps=10)
    get_adapter("lerobot").resolve(pipe, tmp_path / "clip")  # the action size, as the run's store recorded it
    models = Models(resolve_models(pipe, "tiny"), pipe, torch.device("cpu"), torch.float32)
    full = encode_clips(pipe, models, [clip.frames], [clip.action], 10, clip.task)

    def no_vlm(*a, **k):
        raise AssertionError("the VLM ran")

    monkeypatch.setattr(models.vlm, "run", no_vlm)
    bare = encode_clips(pipe, models, [clip.frames], [clip.action], 10, clip.task, vlm=False)
    a, b = Store.open(full), Store.open(bare)
    try:
        for name in [n for n in a.schema() if n.startswith(("vjepa/", "targets/", "frames/", "meta/"))]:
            assert np.array_equal(a.read(name, slice(0, 1)), b.read(name, slice(0, 1))), name
        assert a.read("vlm/ar_len", slice(0, 1))[0] > 0 and b.read("vlm/ar_len", slice(0, 1))[0] == 0
        assert int(b.read("done", slice(0, 1)).sum()) == 1
    finally:
        drop(full)
        drop(bare)
