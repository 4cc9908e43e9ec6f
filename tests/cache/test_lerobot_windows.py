"""LeRobot windows (thinkjepa_cache/datasets/lerobot.py): with `sampling.window_stride` every window the
episodes hold, overlapping and grouped by episode; with `sampling.dense_stride` k a frame skip whose every
sampled frame carries the k actions to the next one, checked like any other (a non-finite skipped action
is a recorded failure naming its frame); an observed block that is not past_frames x k is one line, and
planning such a store is refused."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from thinkjepa_cache.build.in_memory import check_encodable
from thinkjepa_cache.datasets import get_adapter, resolve_pipeline
from thinkjepa_cache.datasets.sampling import sample_clip
from thinkjepa_cache.formats.lerobot_writer import Episode, write_dataset
from thinkjepa_cache.infra.errors import SampleError, UserError

pytestmark = pytest.mark.integration
LENGTH = 30


def episode(e: int, bad_at: int | None = None) -> Episode:
    rng = np.random.default_rng(e)
    action = (100 * e + np.arange(LENGTH * 2, dtype=np.float32)).reshape(LENGTH, 2)  # each value names its frame
    if bad_at is not None:
        action[bad_at, 0] = np.nan
    return Episode(frames=rng.integers(0, 255, (LENGTH, 16, 16, 3), dtype=np.uint8), action=action,
                   state=np.arange(LENGTH * 5, dtype=np.float32).reshape(LENGTH, 5), reward=np.zeros(LENGTH, np.float32),
                   success=np.zeros(LENGTH, bool), done=np.arange(LENGTH) == LENGTH - 1, task="push")


def pusher(**sampling):
    pipe = resolve_pipeline("pusher")
    return dataclasses.replace(pipe, sampling=dataclasses.replace(pipe.sampling, **sampling))


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "eps"
    write_dataset(out, [episode(0), episode(1, bad_at=9)], fps=10)
    return out


def walked(root, pipe):
    adapter = get_adapter("lerobot")
    adapter.resolve(pipe, root)
    return adapter, adapter.walk(root)


def test_a_window_stride_gives_every_window_the_episodes_hold(root):
    _, back_to_back = walked(root, pusher())
    assert [json.loads(r["extra"])["start"] for r in back_to_back if r["group"] == "episode_000000"] == [0, 12]
    _, rows = walked(root, pusher(window_stride=3))
    starts = [json.loads(r["extra"])["start"] for r in rows if r["group"] == "episode_000000"]
    assert starts == list(range(0, LENGTH - 12 + 1, 3))  # (30 - 12) // 3 + 1 = 7 overlapping windows
    assert {r["group"] for r in rows} == {"episode_000000", "episode_000001"}


def test_a_frame_skip_carries_the_k_actions_of_each_step_and_checks_them(root):
    pipe = pusher(dense_stride=2, observed_frames=8)
    adapter, rows = walked(root, pipe)
    assert [json.loads(r["extra"])["length"] for r in rows] == [24, 24]  # (4 + 8) sampled frames x 2
    clip = sample_clip(24, pipe.sampling)
    assert np.array_equal(np.concatenate([clip.past, clip.future]), np.arange(0, 24, 2))
    t = adapter.targets(rows[0], root, clip, pipe)
    want = episode(0).action[:24].reshape(12, 4)  # step s: the actions of frames 2s and 2s + 1
    assert np.array_equal(t["actions"], want) and np.array_equal(t["state"], episode(0).state[0:24:2])
    with pytest.raises(SampleError, match=r"non-finite values \(frame 9\)"):  # a skipped frame's action, not a sampled one
        adapter.targets(rows[1], root, clip, pipe)
    with pytest.raises(UserError, match="observed_frames = past_frames x dense_stride"):
        walked(root, pusher(dense_stride=2))
    # plan (and a planning grid, before any cell) refuse it: the planner executes one action per latent step
    with pytest.raises(UserError, match="a frame skip"):
        check_encodable(pipe, "runs/skip")
    check_encodable(pusher(), "runs/plain")
