"""LeRobot datasets (v3.0, and v2.1 where its layout differs): robot episodes with actions, as rollout windows.

What is read (docs/datasets.md, "LeRobot"): `meta/info.json` (version, fps, features, path templates,
splits), the episode metadata (v3.0 `meta/episodes/chunk-*/file-*.parquet`; v2.1 `meta/episodes.jsonl`),
the task strings (v3.0 `meta/tasks.parquet`; v2.1 `meta/tasks.jsonl`), the frame rows of the Parquet
data files (action, state, timestamp) and one camera's mp4, addressed by timestamp (a v3.0 video file
holds several episodes; the episode metadata says where each starts). Not read: stats, images stored
inside Parquet (`dtype: image`), other cameras, rewards.

Each episode gives `length // (past_frames + future_frames)` non-overlapping windows (BAIR's protocol:
an observed block, then the rollout blocks), each a manifest row grouped by its episode, so a split
never divides an episode. The dataset's own `splits` (info.json) are kept when they name more than
`train`; otherwise episodes are split by the pipeline's seeded ratios. The episode's task string goes
into the row's `extra` as `task`: `vlm.prompt_context = "task"` appends it to the VLM prompt.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from ..infra.errors import SampleError, UserError
from ..pipeline import Pipeline
from ..sampling import SampledClip
from ..store.schema import TargetSpec
from ..video import read_at_times
from .base import DatasetAdapter

VERSIONS = ("v3.0", "v2.1")


def _info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise UserError(f"{path}: not found (a LeRobot dataset has meta/info.json; is {root} one?)")
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: cannot read it ({type(e).__name__}: {e})") from None
    missing = [k for k in ("codebase_version", "fps", "features", "data_path") if k not in info]
    if missing:
        raise UserError(f"{path}: missing {', '.join(missing)} (not a LeRobot info.json)")
    if info["codebase_version"] not in VERSIONS:
        raise UserError(f"{path}: codebase_version {info['codebase_version']!r}; this adapter reads "
                        f"{' and '.join(VERSIONS)} (convert older datasets with LeRobot's own converter)")
    return info


def _read_parquet(path: Path) -> dict[str, list]:
    import pyarrow.parquet as pq

    if not path.is_file():
        raise UserError(f"{path}: not found (named by the dataset's episode metadata)")
    try:
        return pq.read_table(path).to_pydict()
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: cannot read it ({type(e).__name__}: {e})") from None


@functools.lru_cache(maxsize=16)
def _frames_table(path: str) -> dict[str, np.ndarray]:
    """One data file's columns as numpy (vectors as [rows, dim]); cached, since windows share files."""
    cols = _read_parquet(Path(path))
    return {k: np.asarray(v) for k, v in cols.items()}


class LeRobotMeta:
    """A LeRobot dataset's metadata: version, fps, features, tasks and one record per episode."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.info = _info(self.root)
        self.version = self.info["codebase_version"]
        self.fps = float(self.info["fps"])
        self.features: dict = self.info["features"]
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        self.tasks = self._tasks()
        self.episodes = self._episodes()

    def _tasks(self) -> dict[int, str]:
        meta = self.root / "meta"
        if self.version == "v2.1":
            path = meta / "tasks.jsonl"
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []
            return {int(r["task_index"]): str(r["task"]) for r in rows}
        path = meta / "tasks.parquet"
        if not path.is_file():
            return {}
        cols = _read_parquet(path)
        text = cols.get("task") or cols.get("__index_level_0__")  # pandas writes the task strings as its index
        if text is None:
            raise UserError(f"{path}: no task column (has {sorted(cols)})")
        return {int(i): str(t) for i, t in zip(cols["task_index"], text)}

    def _episodes(self) -> list[dict]:
        meta = self.root / "meta"
        if self.version == "v2.1":
            path = meta / "episodes.jsonl"
            if not path.is_file():
                raise UserError(f"{path}: not found (a v2.1 dataset lists its episodes there)")
            eps = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            size = int(self.info.get("chunks_size", 1000))
            for e in eps:
                e["chunk"] = int(e["episode_index"]) // size
            return sorted(eps, key=lambda e: int(e["episode_index"]))
        files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise UserError(f"{meta / 'episodes'}: no chunk-*/file-*.parquet (a v3.0 dataset keeps its episode metadata there)")
        eps: list[dict] = []
        for f in files:
            cols = _read_parquet(f)
            keys = [k for k in cols if not k.startswith("stats/")]
            eps += [{k: cols[k][i] for k in keys} for i in range(len(cols["episode_index"]))]
        return sorted(eps, key=lambda e: int(e["episode_index"]))

    def data_file(self, ep: dict) -> str:
        if self.version == "v2.1":
            return self.info["data_path"].format(episode_chunk=ep["chunk"], episode_index=int(ep["episode_index"]))
        return self.info["data_path"].format(chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"]))

    def video_file(self, ep: dict, key: str) -> tuple[str, float]:
        """(the camera's video file relative to the root, the time at which this episode starts in it)."""
        template = self.info.get("video_path")
        if not template:
            raise UserError(f"{self.root / 'meta' / 'info.json'}: no video_path (the dataset stores no videos)")
        if self.version == "v2.1":
            return template.format(episode_chunk=ep["chunk"], video_key=key, episode_index=int(ep["episode_index"])), 0.0
        try:
            return (template.format(video_key=key, chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                                    file_index=int(ep[f"videos/{key}/file_index"])),
                    float(ep[f"videos/{key}/from_timestamp"]))
        except KeyError as e:
            raise UserError(f"{self.root / 'meta' / 'episodes'}: episode {ep['episode_index']} has no {e.args[0]} "
                            "(frames without video metadata)") from None

    def own_splits(self) -> dict[int, str]:
        """episode -> split from info.json's `splits` ("train": "0:80", "test": "80:100"), when it names more than train."""
        splits = self.info.get("splits") or {}
        if set(splits) <= {"train"}:
            return {}
        out = {}
        for name, span in splits.items():
            split = {"validation": "val"}.get(name, name)
            if split not in ("train", "val", "test"):
                raise UserError(f"{self.root / 'meta' / 'info.json'}: split {name!r} is not train, val or test")
            lo, hi = (int(x) for x in str(span).split(":"))
            out.update({e: split for e in range(lo, hi)})
        return out


class LeRobotAdapter(DatasetAdapter):
    name = "lerobot"
    split_by = "group"  # whole episodes; "table" when the dataset names its own splits
    group_name = "episode"
    meta: LeRobotMeta | None = None

    def resolve(self, pipe: Pipeline, root: Path) -> None:
        """Fill the pipeline's dataset section from info.json: the camera (default the first video key) and
        the action and state widths, so the store's target shapes are known before any sample is read."""
        super().resolve(pipe, root)
        meta = self.meta = LeRobotMeta(root)  # walk reads it again only for another folder
        d = pipe.dataset
        info = root / "meta" / "info.json"
        if not meta.video_keys:
            raise UserError(f"{info}: no feature of dtype 'video' (this adapter reads frames from the mp4 files)")
        camera = d.camera or meta.video_keys[0]
        if camera not in meta.video_keys:
            raise UserError(f"{info}: no camera {camera!r} (dataset.camera); the dataset has {', '.join(meta.video_keys)}")
        for role, key in (("action_key", d.action_key), ("state_key", d.state_key)):
            if key and key not in meta.features:
                raise UserError(f"{info}: no feature {key!r} (dataset.{role}); features: {', '.join(sorted(meta.features))}")
        width = lambda key: int(np.prod(meta.features[key]["shape"])) if key else 0  # noqa: E731
        found = {"camera": camera, "action_dim": width(d.action_key), "state_dim": width(d.state_key)}
        for key, value in found.items():
            if getattr(d, key) not in ("", 0, value):
                raise UserError(f"{info}: dataset.{key} is {getattr(d, key)!r} in the pipeline, {value!r} in the dataset; "
                                "build this dataset with its own pipeline (or a fresh store)")
            setattr(d, key, value)

    def walk(self, root: Path) -> list[dict]:
        pipe = self.pipeline()
        meta = self.meta if self.meta is not None and self.meta.root == Path(root) else LeRobotMeta(root)
        window = pipe.sampling.past_frames + pipe.sampling.future_frames
        splits = meta.own_splits()
        self.split_by = "table" if splits else "group"
        rows = []
        for ep in meta.episodes:
            e = int(ep["episode_index"])
            video, start_time = meta.video_file(ep, pipe.dataset.camera)
            tasks = ep.get("tasks") or []
            task = str(tasks[0]) if len(tasks) else meta.tasks.get(int(ep.get("task_index", -1)), "")
            for w in range(int(ep["length"]) // window):
                extra = {"episode": e, "start": w * window, "length": window, "data": meta.data_file(ep),
                         "video_start": start_time, "fps": meta.fps, "task": task}
                row = {"sample_id": f"episode_{e:06d}/w{w:03d}", "video": video, "group": f"episode_{e:06d}",
                       "label": -1, "annotation": "", "extra": json.dumps(extra)}
                if e in splits:
                    row["split"] = splits[e]
                rows.append(row)
        if not rows:
            raise UserError(f"{root}: no episode has {window} frames (sampling.past_frames + future_frames); "
                            f"{len(meta.episodes)} episodes, the longest {max((int(e['length']) for e in meta.episodes), default=0)}")
        return rows

    @staticmethod
    def _extra(row: dict) -> dict:
        return json.loads(row["extra"])

    def _rows(self, row: dict, root: Path) -> dict[str, np.ndarray]:
        """The episode's frame rows inside this window, in frame order: column -> [window, ...]."""
        x = self._extra(row)
        table = _frames_table(str(root / x["data"]))
        mine = np.flatnonzero(table["episode_index"] == x["episode"])
        mine = mine[np.argsort(table["frame_index"][mine], kind="stable")]
        if len(mine) < x["start"] + x["length"]:
            raise SampleError(f"{root / x['data']}: episode {x['episode']} has {len(mine)} frame rows, the episode "
                              f"metadata and the window need {x['start'] + x['length']}")
        take = mine[x["start"]:x["start"] + x["length"]]
        return {k: v[take] for k, v in table.items()}

    def num_frames(self, row: dict, root: Path) -> tuple[int, float]:
        x = self._extra(row)
        return int(x["length"]), float(x["fps"])

    def frames(self, row: dict, root: Path, indices: np.ndarray) -> np.ndarray:
        x = self._extra(row)
        times = x["video_start"] + self._rows(row, root)["timestamp"].astype(np.float64)[np.asarray(indices)]
        return read_at_times(self.video_path(row, root), times, tolerance=0.25 / float(x["fps"]))

    def target_specs(self, pipe: Pipeline) -> dict[str, TargetSpec]:
        n = pipe.sampling.past_frames + pipe.sampling.future_frames
        d = pipe.dataset
        if not d.action_dim:
            raise UserError("the lerobot pipeline's dataset.action_dim is unresolved (build from the dataset's folder)")
        specs = {"actions": TargetSpec((n, d.action_dim), "float32", ("frame", "action_dim"))}
        if d.state_dim:
            specs["state"] = TargetSpec((n, d.state_dim), "float32", ("frame", "state_dim"))
        return specs

    def targets(self, row: dict, root: Path, clip: SampledClip, pipe: Pipeline) -> dict[str, np.ndarray]:
        rows = self._rows(row, root)
        idx = np.concatenate([clip.past, clip.future])
        out = {}
        for name, key, width in (("actions", pipe.dataset.action_key, pipe.dataset.action_dim),
                                 ("state", pipe.dataset.state_key, pipe.dataset.state_dim)):
            if not width:
                continue
            if key not in rows:
                raise SampleError(f"{root / self._extra(row)['data']}: no column {key!r}")
            arr = np.stack([np.asarray(v, np.float32).reshape(-1) for v in rows[key][idx]])  # [frames, width]
            if arr.shape[1] != width or not np.isfinite(arr).all():
                raise SampleError(f"{root / self._extra(row)['data']}: {key} is not finite float[{width}] in "
                                  f"episode {self._extra(row)['episode']}")
            out[name] = arr
        return out
