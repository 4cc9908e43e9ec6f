"""Write recorded episodes as a LeRobot v3.0 dataset (the layout of REFERENCE 7 / LeRobot's own writer):
`data/chunk-000/file-NNN.parquet` frame rows, `videos/<camera>/chunk-000/file-NNN.mp4` (episodes
concatenated, h264), `meta/episodes/chunk-000/file-NNN.parquet`, `meta/tasks.parquet`, `meta/stats.json`
and `meta/info.json`, written last so a reader never sees a half-written dataset as complete.

Episodes arrive as `Episode` records; EPISODES_PER_FILE of them share one data and one video file (LeRobot
rolls files by size; a count keeps the memory of one file bounded and the layout deterministic).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..infra.errors import UserError
from ..infra.jsonio import atomic_path, atomic_write
from .video import write_mp4

COLLECTION_FILE = "collect.json"  # beside a dataset `collect` recorded: its options (envs/collect.py)
STAGING = ".episodes"  # beside it, each recorded episode as one file (Episode.save): resumes and merges read them
EPISODES_PER_FILE = 100
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


@dataclass
class Episode:
    """One recorded episode: per frame t the observation before action t, and what followed it."""

    frames: np.ndarray  # [T, H, W, 3] uint8
    action: np.ndarray  # [T, A] float32
    state: np.ndarray | None  # [T, S] float32
    reward: np.ndarray  # [T] float32: the reward after action t
    success: np.ndarray  # [T] bool: info["is_success"] after action t
    done: np.ndarray  # [T] bool: the episode ended after action t
    task: str
    clipped: int = 0  # actions the policy gave outside the action space, clipped (collect --clip-actions)

    def save(self, path: Path) -> None:
        arrays = {k: getattr(self, k) for k in ("frames", "action", "reward", "success", "done")}
        arrays["clipped"] = np.int64(self.clipped)
        if self.state is not None:
            arrays["state"] = self.state
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, task=np.array(self.task), **arrays)

    @classmethod
    def load(cls, path: Path) -> "Episode":
        with np.load(path) as z:
            return cls(frames=z["frames"], action=z["action"], state=z["state"] if "state" in z else None,
                       reward=z["reward"], success=z["success"], done=z["done"], task=str(z["task"]),
                       clipped=int(z["clipped"]) if "clipped" in z else 0)


def staged_file(root, e: int) -> Path:
    """Where a collection at `root` keeps its episode `e` (Episode.save / Episode.load)."""
    return Path(root) / STAGING / f"episode_{e:06d}.npz"


def recorded_env(root) -> dict | None:
    """The env the episodes of the dataset at `root` were recorded in, {"env": id, "env_kwargs": {...}}, from
    the collect.json `collect` writes beside them; None for a dataset collect did not record. A store keeps
    it (its build config's "collection"), so `plan` can check it plans in that env."""
    path = Path(root) / COLLECTION_FILE
    if not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
        return {"env": str(saved["env"]), "env_kwargs": dict(saved.get("env_kwargs") or {})}
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"{path}: not the options file `collect` writes ({type(e).__name__}: {e}); restore it or "
                        "delete it (the store then records no collection)") from None


def _features(ep: Episode, camera: str, fps: int) -> dict:
    h, w = ep.frames.shape[1:3]
    f = {camera: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                  "info": {"video.height": h, "video.width": w, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                           "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}}}
    if ep.state is not None:
        f["observation.state"] = {"dtype": "float32", "shape": [ep.state.shape[1]], "names": None}
    f["action"] = {"dtype": "float32", "shape": [ep.action.shape[1]], "names": None}
    f["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    f["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    f["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                       ("index", "int64"), ("task_index", "int64")):
        f[key] = {"dtype": dtype, "shape": [1], "names": None}
    return f


def _hf_metadata(features: dict) -> bytes:
    """The `huggingface` schema metadata LeRobot's reader (Hugging Face `datasets`) types the columns by."""
    out = {}
    for key, f in features.items():
        if f["dtype"] == "video":
            continue
        value = {"dtype": f["dtype"], "_type": "Value"}
        out[key] = value if f["shape"] == [1] else {"feature": value, "length": f["shape"][0], "_type": "List"}
    return json.dumps({"info": {"features": out}}).encode()


def _column(values: np.ndarray) -> pa.Array:
    values = np.asarray(values)
    if values.ndim == 1:
        return pa.array(values)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _stats(values: np.ndarray) -> dict:
    v = np.asarray(values, np.float64)
    v = v.reshape(len(v), -1)
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(), "std": v.std(0).tolist(),
            "count": [len(v)]}


def write_dataset(out: Path, episodes: list[Episode], fps: int, camera: str = "observation.image",
                  robot_type: str | None = None) -> None:
    """The episodes (in order) as a LeRobot v3.0 dataset under `out`; every file written atomically."""
    out = Path(out)
    features = _features(episodes[0], camera, fps)
    tasks = sorted({ep.task for ep in episodes})
    task_index = {t: i for i, t in enumerate(tasks)}
    ep_rows: dict[str, list] = {k: [] for k in (
        "episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
        "dataset_to_index", f"videos/{camera}/chunk_index", f"videos/{camera}/file_index",
        f"videos/{camera}/from_timestamp", f"videos/{camera}/to_timestamp", "meta/episodes/chunk_index",
        "meta/episodes/file_index")}
    index = 0
    columns_all: dict[str, list[np.ndarray]] = {}
    for file_index, lo in enumerate(range(0, len(episodes), EPISODES_PER_FILE)):
        group = episodes[lo:lo + EPISODES_PER_FILE]
        cols: dict[str, list[np.ndarray]] = {}
        video_time = 0
        for e, ep in enumerate(group, start=lo):
            n = len(ep.frames)
            per = {"action": ep.action.astype(np.float32), "next.reward": ep.reward.astype(np.float32),
                   "next.success": ep.success.astype(bool), "next.done": ep.done.astype(bool),
                   "timestamp": (np.arange(n) / fps).astype(np.float32), "frame_index": np.arange(n, dtype=np.int64),
                   "episode_index": np.full(n, e, np.int64), "index": np.arange(index, index + n, dtype=np.int64),
                   "task_index": np.full(n, task_index[ep.task], np.int64)}
            if ep.state is not None:
                per["observation.state"] = ep.state.astype(np.float32)
            for k, v in per.items():
                cols.setdefault(k, []).append(v)
            for k, v in (("episode_index", e), ("tasks", [ep.task]), ("length", n), ("data/chunk_index", 0),
                         ("data/file_index", file_index), ("dataset_from_index", index), ("dataset_to_index", index + n),
                         (f"videos/{camera}/chunk_index", 0), (f"videos/{camera}/file_index", file_index),
                         (f"videos/{camera}/from_timestamp", video_time / fps),
                         (f"videos/{camera}/to_timestamp", (video_time + n) / fps),
                         ("meta/episodes/chunk_index", 0), ("meta/episodes/file_index", 0)):
                ep_rows[k].append(v)
            index += n
            video_time += n
        order = [k for k in features if k in cols]
        table = pa.table({k: _column(np.concatenate(cols[k])) for k in order})
        table = table.replace_schema_metadata({b"huggingface": _hf_metadata(features)})
        _write_table(out / DATA_PATH.format(chunk_index=0, file_index=file_index), table)
        video = out / VIDEO_PATH.format(video_key=camera, chunk_index=0, file_index=file_index)
        video.parent.mkdir(parents=True, exist_ok=True)
        write_mp4(video, np.concatenate([ep.frames for ep in group]), fps, lossless=True)
        for k, v in cols.items():
            columns_all.setdefault(k, []).extend(v)
    eps = pa.table({k: (pa.array(v, pa.list_(pa.string())) if k == "tasks" else pa.array(v)) for k, v in ep_rows.items()})
    _write_table(out / "meta/episodes/chunk-000/file-000.parquet", eps)
    pandas_index = {"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]}
    task_table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "__index_level_0__": pa.array(tasks)})
    _write_table(out / "meta/tasks.parquet", task_table.replace_schema_metadata({b"pandas": json.dumps(pandas_index).encode()}))
    stats = {k: _stats(np.concatenate(v)) for k, v in columns_all.items()}
    frames = np.concatenate([ep.frames for ep in episodes])  # [N, H, W, 3]
    px = frames.reshape(-1, 3).astype(np.float64) / 255.0
    stats[camera] = {s: [[[x]] for x in getattr(px, s)(0).tolist()] for s in ("min", "max", "mean", "std")}
    stats[camera]["count"] = [len(frames)]
    atomic_write(out / "meta/stats.json", json.dumps(stats, indent=2))
    total = sum(len(ep.frames) for ep in episodes)
    info = {"codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": len(episodes), "total_frames": total,
            "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features}
    atomic_write(out / "meta/info.json", json.dumps(info, indent=4))


def _write_table(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
