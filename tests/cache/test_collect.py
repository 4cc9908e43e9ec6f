"""`thinkjepa-cache collect`: Gymnasium episodes recorded as a LeRobot v3.0 dataset; killed and resumed,
it equals an uninterrupted collection; other envs with image observations work the same way; an env
without pixels, a folder that is not a collection, or changed options are one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import TESTS

from thinkjepa_cache.datasets.lerobot import LeRobotMeta
from thinkjepa_cache.envs.collect import CollectOptions, collect

pytestmark = pytest.mark.integration
HERE = TESTS / "lerobot"
DOT = "policies:thinkjepa-test/DotEnv-v0"  # gymnasium imports the module named before the colon


def decoded(path: Path) -> np.ndarray:
    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def dataset_files(root: Path) -> dict[str, object]:
    """Everything a reader sees: the Parquet tables, the JSON metadata and the decoded video frames."""
    out: dict[str, object] = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel.startswith(".episodes") or not p.is_file():
            continue
        if p.suffix == ".parquet":
            out[rel] = pq.read_table(p).to_pydict()
        elif p.suffix == ".json":
            out[rel] = json.loads(p.read_text())
        elif p.suffix == ".mp4":
            out[rel] = decoded(p)
    return out


def run_collect(out: Path, *args, kill_at: str | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": f"{HERE}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    env.pop("THINKJEPA_TEST_KILL_AT", None)
    if kill_at:
        env["THINKJEPA_TEST_KILL_AT"] = kill_at
    return subprocess.run([sys.executable, "-m", "thinkjepa_cache", "collect", "--out", str(out), "--no-progress", *args],
                          capture_output=True, text=True, env=env, timeout=600)


def test_a_killed_collection_resumes_to_the_same_dataset(tmp_path):
    args = ["--episodes", "4", "--max-steps", "12", "--policy", "policies:killer", "--seed", "5"]
    whole = run_collect(tmp_path / "whole", *args)
    assert whole.returncode == 0, whole.stderr
    killed = run_collect(tmp_path / "resumed", *args, kill_at="7,6")  # episode 2 (seed 5 + 2), mid-episode
    assert killed.returncode == -9, killed.stderr
    staged = sorted(p.name for p in (tmp_path / "resumed" / ".episodes").glob("*.npz"))
    assert staged == ["episode_000000.npz", "episode_000001.npz"]  # episode 2 never half-written
    assert not (tmp_path / "resumed" / "meta" / "info.json").exists()
    resumed = run_collect(tmp_path / "resumed", *args)
    assert resumed.returncode == 0 and "4 episodes (2 resumed)" in resumed.stdout, resumed.stdout + resumed.stderr
    a, b = dataset_files(tmp_path / "whole"), dataset_files(tmp_path / "resumed")
    assert sorted(a) == sorted(b) and len(a) == 7
    for key in a:
        if isinstance(a[key], np.ndarray):
            assert np.array_equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


def test_the_collected_dataset_holds_the_episodes(tmp_path):
    out = tmp_path / "pusher"
    res = collect(out, CollectOptions(episodes=3, max_steps=10, action_repeat=2, seed=1))
    assert res == {"episodes": 3, "resumed": 0, "frames": 30, "successes": 0, "clipped": 0}
    meta = LeRobotMeta(out)
    assert meta.version == "v3.0" and meta.fps == 10 and meta.video_keys == ["observation.image"]
    assert [int(e["length"]) for e in meta.episodes] == [10, 10, 10]
    assert meta.tasks == {0: "push the red box onto the green goal"}
    data = pq.read_table(out / meta.data_file(meta.episodes[0])).to_pydict()
    act = np.asarray(data["action"])  # [30, 2]
    assert act.shape == (30, 2) and np.array_equal(act[0], act[1]) and not np.array_equal(act[1], act[2])  # held twice
    assert np.asarray(data["observation.state"]).shape == (30, 5)
    import gymnasium as gym

    import thinkjepa_cache.envs  # noqa: F401

    env = gym.make("thinkjepa/Pusher-v0")
    obs, _ = env.reset(seed=2)  # episode 1 of seed 1
    frames = decoded(out / "videos/observation.image/chunk-000/file-000.mp4")
    assert frames.shape == (30, 64, 64, 3)
    assert np.abs(frames[10].astype(int) - obs).mean() < 2  # lossless h264 in yuv420p: chroma subsampled only
    again = collect(out, CollectOptions(episodes=3, max_steps=10, action_repeat=2, seed=1))
    assert again["resumed"] == 3


def test_a_collection_is_not_extended_once_the_env_renders_differently(tmp_path, monkeypatch):
    """Same options, other pictures (the env's camera or renderer changed in code): extending is one line,
    before anything is written; the collection as it was still resumes."""
    import thinkjepa_cache.envs.collect as collecting

    out, opts = tmp_path / "pusher", CollectOptions(episodes=2, max_steps=4, seed=3)
    collect(out, opts)
    before = sorted(p.name for p in (out / ".episodes").iterdir())
    real = collecting.image_of
    monkeypatch.setattr(collecting, "image_of", lambda obs, env: real(obs, env)[:, ::-1].copy())  # the camera mirrored
    with pytest.raises(collecting.UserError, match=r"renders episode 0's first frame \(seed 3\) differently"):
        collect(out, CollectOptions(episodes=4, max_steps=4, seed=3))
    assert sorted(p.name for p in (out / ".episodes").iterdir()) == before
    monkeypatch.setattr(collecting, "image_of", real)
    assert collect(out, CollectOptions(episodes=4, max_steps=4, seed=3))["resumed"] == 2


def test_another_env_with_images_works_the_same_way_and_one_without_is_refused(tmp_path):
    r = run_collect(tmp_path / "dot", "--env", DOT, "--episodes", "2", "--max-steps", "6")
    assert r.returncode == 0, r.stderr
    meta = LeRobotMeta(tmp_path / "dot")
    assert meta.features["observation.image"]["shape"] == [32, 32, 3] and meta.fps == 5
    r = run_collect(tmp_path / "vec", "--env", "policies:thinkjepa-test/VectorEnv-v0", "--episodes", "1")
    assert r.returncode == 2 and "neither its observations nor render() are RGB images" in r.stderr, r.stderr
    assert not (tmp_path / "vec").exists()  # refused before anything was written
    r = run_collect(tmp_path / "dot", "--env", DOT, "--episodes", "2", "--max-steps", "6", "--seed", "9")
    assert r.returncode == 2 and "collected with other options (seed=0)" in r.stderr, r.stderr
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    r = run_collect(tmp_path / "mine", "--episodes", "1")
    assert r.returncode == 2 and "not empty and not a collection" in r.stderr
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    r = run_collect(tmp_path / "x", "--env", "NoSuchEnv-v9", "--episodes", "1")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--env NoSuchEnv-v9" in r.stderr, r.stderr


def test_collections_of_one_env_merge_into_one_dataset_and_others_are_refused(tmp_path):
    """merge: the sources' episodes in order, as collect would have written them, itself a collection
    (merged again); another env, an unfinished collection or a used --out is one line, nothing written."""
    from thinkjepa_cache.envs.merge import merge
    from thinkjepa_cache.formats.lerobot_writer import recorded_env
    from thinkjepa_cache.infra.errors import UserError

    a, b = tmp_path / "a", tmp_path / "b"
    collect(a, CollectOptions(episodes=2, max_steps=5, seed=0))
    collect(b, CollectOptions(episodes=1, max_steps=7, policy="push", seed=3))
    lengths = [int(e["length"]) for src in (a, b) for e in LeRobotMeta(src).episodes]
    assert merge(tmp_path / "ab", [a, b]) == {"episodes": 3, "frames": sum(lengths)}
    meta = LeRobotMeta(tmp_path / "ab")
    assert [int(e["length"]) for e in meta.episodes] == lengths
    joined = dataset_files(tmp_path / "ab")
    video = "videos/observation.image/chunk-000/file-000.mp4"
    parts = [dataset_files(a)[video], dataset_files(b)[video]]
    assert np.array_equal(joined[video], np.concatenate(parts))  # the frames, in order, as each source holds them
    data = pq.read_table(tmp_path / "ab" / meta.data_file(meta.episodes[2])).to_pydict()
    own = pq.read_table(b / LeRobotMeta(b).data_file(LeRobotMeta(b).episodes[0])).to_pydict()
    assert data["action"][10:] == own["action"] and data["episode_index"][10:] == [2] * lengths[2]
    assert recorded_env(tmp_path / "ab") == recorded_env(a) == {"env": "thinkjepa/Pusher-v0", "env_kwargs": {}}
    assert merge(tmp_path / "aba", [tmp_path / "ab", a])["episodes"] == 5  # a merged dataset merges again

    other = tmp_path / "dot"
    assert run_collect(other, "--env", DOT, "--episodes", "1", "--max-steps", "4").returncode == 0
    with pytest.raises(UserError, match="recorded in .*DotEnv.*merge joins episodes of one env"):
        merge(tmp_path / "x", [a, other])
    (b / ".episodes" / "episode_000000.npz").unlink()
    with pytest.raises(UserError, match="an unfinished collection \\(0 of 1 episodes staged\\)"):
        merge(tmp_path / "x", [a, b])
    with pytest.raises(UserError, match="not a collection"):
        merge(tmp_path / "x", [a, tmp_path])
    with pytest.raises(UserError, match="--out .*ab: not a new or empty folder"):
        merge(tmp_path / "ab", [a, a])
    assert not (tmp_path / "x").exists()
