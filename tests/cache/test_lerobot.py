"""The LeRobot adapter: a dataset written by LeRobot's own writer builds to a store whose frames are the
source frames at the stored indices and whose actions are the Parquet rows; v2.1's layout reads the same;
bad datasets are one line naming the file; collect -> build -> fit -> eval, rollout, render end to end.

LeRobot's writer runs in its own interpreter (THINKJEPA_LEROBOT_PYTHON, set by .ci/run): `lerobot-dataset`
pins versions that cannot share an environment with ours (docs/dependencies.md)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from thinkjepa_cache.datasets import get_adapter
from thinkjepa_cache.envs.collect import CollectOptions, collect
from thinkjepa_cache.formats.pipeline import load_pipeline_file
from thinkjepa_cache.formats.video import write_mp4
from thinkjepa_cache.store import Store

from conftest import TESTS, run_captured
from datautil import small_pipeline

pytestmark = pytest.mark.integration
HERE = TESTS / "lerobot"
LEROBOT_PYTHON = os.environ.get("THINKJEPA_LEROBOT_PYTHON", "")


def lerobot(script: str, *args) -> subprocess.CompletedProcess:
    if not LEROBOT_PYTHON:
        pytest.skip("THINKJEPA_LEROBOT_PYTHON is unset: no interpreter with LeRobot's dataset code (.ci/run makes one)")
    env = {**os.environ, "PYTHONPATH": str(HERE / "torchvision_standin")}
    r = subprocess.run([LEROBOT_PYTHON, str(HERE / script), *map(str, args)], capture_output=True, text=True, env=env,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def decoded(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of a video and its time (s), decoded independently of the adapter."""
    with av.open(str(path)) as c:
        frames = list(c.decode(video=0))
        return np.stack([f.to_ndarray(format="rgb24") for f in frames]), np.array([float(f.time) for f in frames])


def cache(*args):
    from thinkjepa_cache.cli import main

    return run_captured(main, args)


def train(*args):
    from thinkjepa_train.cli import main

    return run_captured(main, args)


def pusher_pipeline(tmp: Path, **edits) -> Path:
    return small_pipeline(tmp, "pusher", {"max_enc_tokens = 512": "max_enc_tokens = 256", **edits})


def check_store_against_source(store: Path, root: Path, tiny_models) -> None:
    """Each sample's frames (decoded from the source video at the episode's timestamps, as stored in
    frames/*) encode to the stored latents, and its actions are the Parquet rows of those frames."""
    st = Store.open(store)
    pipe = st.header.pipeline
    info = json.loads((root / "meta/info.json").read_text())
    for i, sid in enumerate(st.strings("sample_id")):
        ep, w = int(sid.split("/")[0][8:]), int(sid.split("/w")[1])
        data = pq.read_table(root / info["data_path"].format(chunk_index=0, file_index=0)).to_pydict()
        rows = [k for k, e in enumerate(data["episode_index"]) if e == ep]
        window = pipe.sampling.past_frames + pipe.sampling.future_frames
        idx = np.concatenate([st.read("frames/past", i), st.read("frames/future", i)])
        mine = [rows[w * window + j] for j in idx]
        assert np.array_equal(st.read("targets/actions", i), np.asarray(data["action"], np.float32)[mine])
        episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
        start = episodes["videos/observation.image/from_timestamp"][ep]
        frames, times = decoded(root / "videos/observation.image/chunk-000/file-000.mp4")
        want = [int(np.argmin(np.abs(times - (start + data["timestamp"][k])))) for k in mine]
        src = frames[want[:pipe.sampling.past_frames]]  # [Tp, H, W, 3], the observed block
        fed = torch.from_numpy(np.repeat(src, 2, axis=0)[None])  # each frame twice (repeat_frames = 2)
        latents = tiny_models.vjepa.encode(fed)[0].float().numpy()  # [Tp, P, D]
        stored = st.read("vjepa/past", i).astype(np.float32)
        assert np.abs(latents - stored).max() <= 0.02 * np.abs(latents).max(), sid  # bf16 rounding only


def test_a_dataset_written_by_lerobots_own_writer_builds_exactly(tmp_path, tiny_models):
    root = tmp_path / "lerobot"
    lerobot("write_with_lerobot.py", root, 3, 12, 0)  # 3 episodes x 12 frames: one window each
    written = np.load(tmp_path / "written.npz")
    store = tmp_path / "lr.zarr"
    code, out, err = cache("build", "--dataset", pusher_pipeline(tmp_path), "--root", root, "--store", store,
                           "--no-progress", "--decode-workers", "0")
    assert code == 0, out + err
    st = Store.open(store)
    assert st.header.pipeline.dataset.camera == "observation.image" and st.header.pipeline.dataset.state_dim == 3
    check_store_against_source(store, root, tiny_models)
    for i in range(3):  # the writer's own arrays: actions exactly, frames through AV1 (lossy) within a few levels
        assert np.array_equal(st.read("targets/actions", i), written["action"][12 * i:12 * i + 12])
        assert np.array_equal(st.read("targets/state", i), written["state"][12 * i:12 * i + 12])
    row = {r["sample_id"]: r for r in _walk(root, pusher_pipeline(tmp_path))}["episode_000001/w000"]
    got = get_adapter("lerobot").frames(row, root, np.arange(12))
    assert np.abs(got.astype(int) - written["image"][12:24]).mean() < 4
    assert json.loads(row["extra"])["task"] == "push the block right"


def test_lerobots_reader_opens_a_collected_dataset(tmp_path):
    root = tmp_path / "pusher"
    collect(root, CollectOptions(episodes=3, max_steps=8, seed=2))
    got = json.loads(lerobot("read_with_lerobot.py", root).stdout.strip().splitlines()[-1])
    data = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    assert got["episodes"] == 3 and got["frames"] == 24 and got["fps"] == 10
    assert got["video_keys"] == ["observation.image"] and got["tasks"] == ["push the red box onto the green goal"]
    assert got["action"] == data["action"] and got["from_timestamp"] == [0.0, 0.8, 1.6]


def _walk(root: Path, pipeline: Path) -> list[dict]:
    pipe = load_pipeline_file(pipeline)
    ad = get_adapter("lerobot")
    ad.resolve(pipe, root)
    return ad.walk(root)


def v21_dataset(root: Path, episodes: int = 2, frames: int = 12) -> dict:
    """A LeRobot v2.1 dataset as its layout has it: one Parquet file and one mp4 per episode, JSON-lines meta."""
    rng = np.random.default_rng(0)
    truth = {"frames": [], "action": []}
    for sub in ("meta", "data/chunk-000", "videos/chunk-000/observation.images.top"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for e in range(episodes):
        yy, xx = np.mgrid[0:32, 0:32]
        imgs = np.stack([np.stack([(xx * 6 + 9 * t) % 256, (yy * 6 + 40 * e) % 256, np.full((32, 32), 20 * t)], -1)
                         for t in range(frames)]).astype(np.uint8)  # smooth: yuv420p's chroma subsampling keeps it
        act = rng.normal(size=(frames, 3)).astype(np.float32)
        write_mp4(root / f"videos/chunk-000/observation.images.top/episode_{e:06d}.mp4", imgs, 10, lossless=True)
        table = pa.table({"action": pa.FixedSizeListArray.from_arrays(pa.array(act.reshape(-1)), 3),
                          "timestamp": pa.array(np.arange(frames, dtype=np.float32) / 10),
                          "frame_index": pa.array(np.arange(frames)), "episode_index": pa.array(np.full(frames, e)),
                          "index": pa.array(np.arange(frames) + e * frames), "task_index": pa.array(np.full(frames, e))})
        pq.write_table(table, root / f"data/chunk-000/episode_{e:06d}.parquet")
        truth["frames"].append(imgs)
        truth["action"].append(act)
    (root / "meta/episodes.jsonl").write_text("".join(json.dumps({"episode_index": e, "tasks": [f"task {e}"], "length": frames}) + "\n"
                                                      for e in range(episodes)))
    (root / "meta/tasks.jsonl").write_text("".join(json.dumps({"task_index": e, "task": f"task {e}"}) + "\n" for e in range(episodes)))
    info = {"codebase_version": "v2.1", "fps": 10, "chunks_size": 1000, "total_episodes": episodes,
            "splits": {"train": "0:1", "test": f"1:{episodes}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": {"observation.images.top": {"dtype": "video", "shape": [32, 32, 3]},
                         "action": {"dtype": "float32", "shape": [3]}}}
    (root / "meta/info.json").write_text(json.dumps(info))
    return truth


def test_v21_layout_reads_the_same_with_the_datasets_own_splits(tmp_path):
    root = tmp_path / "v21"
    truth = v21_dataset(root)
    pipe = load_pipeline_file(pusher_pipeline(tmp_path))
    pipe.dataset.state_key = ""  # this dataset records no state
    ad = get_adapter("lerobot")
    ad.resolve(pipe, root)
    rows = ad.walk(root)
    assert pipe.dataset.camera == "observation.images.top" and pipe.dataset.action_dim == 3
    assert [(r["sample_id"], r["split"]) for r in rows] == [("episode_000000/w000", "train"), ("episode_000001/w000", "test")]
    assert ad.split_by == "table"
    from thinkjepa_cache.datasets.sampling import sample_clip

    for e, row in enumerate(rows):
        clip = sample_clip(ad.num_frames(row, root)[0], pipe.sampling)
        idx = np.concatenate([clip.past, clip.future])
        assert np.array_equal(ad.frames(row, root, idx), get_adapter("videos").frames(
            {"video": f"videos/chunk-000/observation.images.top/episode_{e:06d}.mp4"}, root, idx))
        assert np.abs(ad.frames(row, root, idx).astype(int) - truth["frames"][e][idx]).mean() < 3
        assert np.array_equal(ad.targets(row, root, clip, pipe)["actions"], truth["action"][e][idx])
        assert json.loads(row["extra"])["task"] == f"task {e}"


def test_bad_datasets_are_one_line_naming_the_file(tmp_path):
    root = tmp_path / "pusher"
    collect(root, CollectOptions(episodes=2, max_steps=12, seed=0))
    pipeline = pusher_pipeline(tmp_path)
    code, _, err = cache("manifest", "--dataset", pipeline, "--root", tmp_path)
    assert code == 2 and f"{tmp_path / 'meta' / 'info.json'}: not found" in err, err
    (tmp_path / "other").mkdir()
    camera = pusher_pipeline(tmp_path / "other", **{'task = "rollout"': 'task = "rollout"\ncamera = "wrist"'})
    code, _, err = cache("manifest", "--dataset", camera, "--root", root, "--out", tmp_path / "m.parquet")
    assert code == 2 and "no camera 'wrist' (dataset.camera); the dataset has observation.image" in err, err
    assert err.strip().count("\n") == 0
    # timestamps that do not match the video, and frames without their video: recorded failures naming the file
    data = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(data)
    shifted = t.set_column(t.schema.get_field_index("timestamp"), "timestamp",
                           pa.array(np.asarray(t.column("timestamp")) + np.where(np.asarray(t.column("episode_index")) == 1, 0.05, 0), pa.float32()))
    pq.write_table(shifted.replace_schema_metadata(t.schema.metadata), data)
    store = tmp_path / "bad.zarr"
    code, out, err = cache("build", "--dataset", pipeline, "--root", root, "--store", store, "--no-progress",
                           "--decode-workers", "0")
    assert code == 3, out + err
    assert "episode_000001/w000" in out and "no frame within 0.0250s of t=" in out and "file-000.mp4" in out, out
    (root / "videos/observation.image/chunk-000/file-000.mp4").unlink()  # frames without their video
    code, _, err = cache("build", "--dataset", pipeline, "--root", root, "--store", store, "--no-progress",
                         "--decode-workers", "0", "--retry-failed")
    assert code == 2 and "video file 'videos/observation.image/chunk-000/file-000.mp4' does not exist" in err, err


def test_collect_build_fit_eval_rollout_render_end_to_end(tmp_path, tiny_models):
    root = tmp_path / "pusher"
    collect(root, CollectOptions(episodes=8, max_steps=24, action_repeat=3, seed=0))  # 8 episodes x 2 windows
    store = tmp_path / "pusher.zarr"
    code, out, err = cache("build", "--dataset", pusher_pipeline(tmp_path), "--root", root, "--store", store,
                           "--no-progress", "--decode-workers", "0")
    assert code == 0, out + err
    check_store_against_source(store, root, tiny_models)
    st = Store.open(store)
    by_episode: dict[str, set] = {}
    for sid, split in zip(st.strings("sample_id"), st.strings("split")):
        by_episode.setdefault(sid.split("/")[0], set()).add(split)
    assert len(by_episode) == 8 and all(len(s) == 1 for s in by_episode.values())  # an episode never straddles splits
    assert st.header.num_samples > 8  # episodes of 24 frames give two 12-frame windows (one ends early, at the goal)
    run = tmp_path / "run"
    code, _, err = train("fit", "--store", store, "--out", run, "--epochs", 2, "--dim", 32, "--depth", 1, "--heads", 2,
                         "--eval-split", "test", "--no-progress")
    assert code == 0, err
    for args in (("eval", "--run", run, "--split", "test"), ("rollout", "--run", run, "--split", "test"),
                 ("render", "--run", run, "--samples", "0", "--out", tmp_path / "render", "--root", root, "--width", 64)):
        code, _, err = train(*args)
        assert code == 0, (args[0], err)
    assert (tmp_path / "render" / "render.json").is_file()
    ev = json.loads((run / "eval-test.json").read_text())
    assert ev["samples"] >= 1 and np.isfinite(ev["fd"])
