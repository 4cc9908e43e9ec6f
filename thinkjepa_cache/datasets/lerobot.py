"""LeRobot datasets (v3.0, and v2.1 where its layout differs): robot episodes with actions, as rollout windows.

What is read (docs/datasets.md, "LeRobot"): `meta/info.json` (version, fps, features, path templates,
splits), the episode metadata (v3.0 `meta/episodes/chunk-*/file-*.parquet`; v2.1 `meta/episodes.jsonl`),
the task strings (v3.0 `meta/tasks.parquet`; v2.1 `meta/tasks.jsonl`), the frame rows of the Parquet
data files (action, state, timestamp) and one camera's mp4, addressed by timestamp (a v3.0 video file
holds several episodes; the episode metadata says where each starts). Not read: stats, images stored
inside Parquet (`dtype: image`), other cameras, rewards.

Each episode gives windows of `past_frames + future_frames` sampled frames (BAIR's protocol: an observed
block, then the rollout blocks), back to back or, with `sampling.window_stride`, one starting every that
many frames (overlapping: every window the episodes hold); each is a manifest row grouped by its episode,
so a split never divides an episode. `sampling.dense_stride` k is a frame skip: a sampled frame every k
steps (a window spans (past + future) k frames, observed_frames = past_frames k), and each sampled frame's
action is the k actions taken from it to the next, concatenated (DINO-WM's frameskip), so one latent step
carries every action that moved it. The dataset's own `splits` (info.json) are kept when they name more than
`train`; otherwise episodes are split by the pipeline's seeded ratios. The episode's task string goes
into the row's `extra` as `task`: `vlm.prompt_context = "task"` appends it to the VLM prompt.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from ..formats.pipeline import Pipeline
from ..formats.video import probe, read_at_times
from ..infra.errors import SampleError, UserError
from ..store.schema import TargetSpec
from .base import DatasetAdapter, confined
from .sampling import SampledClip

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


@functools.lru_cache(maxsize=64)
def _video_fps(path: str) -> float:
    """A video file's frame rate from its header (0 when it gives none); cached, since windows share files."""
    return probe(path)[1]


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

    def _path(self, key: str, ep: dict, **fields) -> str:
        """info.json's `key` template filled for one episode, confined to the root: an unknown field or a
        path that leaves the root is one line naming the template (metadata from a hub is untrusted)."""
        template = self.info.get(key)
        where = f"{self.root / 'meta' / 'info.json'}: {key}"
        if not isinstance(template, str) or not template:
            raise UserError(f"{where}: not a path template ({template!r})")
        try:
            rel = template.format(**fields)
        except (KeyError, IndexError) as e:
            raise UserError(f"{where} {template!r} names the field {{{e.args[0]}}}, which a {self.version} dataset "
                            f"does not fill (it fills {', '.join('{' + f + '}' for f in fields)})") from None
        except ValueError as e:
            raise UserError(f"{where} {template!r}: not a format template ({e})") from None
        return confined(self.root, rel, f"{where} (episode {int(ep['episode_index'])})")

    def data_file(self, ep: dict) -> str:
        if self.version == "v2.1":
            return self._path("data_path", ep, episode_chunk=ep["chunk"], episode_index=int(ep["episode_index"]))
        return self._path("data_path", ep, chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"]))

    def video_file(self, ep: dict, key: str) -> tuple[str, float]:
        """(the camera's video file relative to the root, the time at which this episode starts in it)."""
        if not self.info.get("video_path"):
            raise UserError(f"{self.root / 'meta' / 'info.json'}: no video_path (the dataset stores no videos)")
        if self.version == "v2.1":
            return self._path("video_path", ep, episode_chunk=ep["chunk"], video_key=key,
                              episode_index=int(ep["episode_index"])), 0.0
        try:
            return (self._path("video_path", ep, video_key=key, chunk_index=int(ep[f"videos/{key}/chunk_index"]),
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
    walk_is_cheap = True  # info.json and the episode metadata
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
        if d.state_key == "auto":  # the generic pipeline: the conventional state column when the dataset has one
            d.state_key = "observation.state" if "observation.state" in meta.features else ""
        for role, key in (("action_key", d.action_key), ("state_key", d.state_key)):
            if key and key not in meta.features:
                raise UserError(f"{info}: no feature {key!r} (dataset.{role}); features: {', '.join(sorted(meta.features))}")
        stream_fps = (meta.features[camera].get("info") or {}).get("video.fps")
        if stream_fps is not None and abs(float(stream_fps) - meta.fps) > 1e-3:
            raise UserError(f"{info}: fps is {meta.fps:g} but the camera {camera!r} says video.fps {float(stream_fps):g}; "
                            "the frames would be read at the wrong times (fix info.json)")
        width = lambda key: int(np.prod(meta.features[key]["shape"])) if key else 0  # noqa: E731
        found = {"camera": camera, "action_dim": width(d.action_key), "state_dim": width(d.state_key)}
        for key, value in found.items():
            if getattr(d, key) not in ("", 0, value):
                raise UserError(f"{info}: dataset.{key} is {getattr(d, key)!r} in the pipeline, {value!r} in the dataset; "
                                "build this dataset with its own pipeline (or a fresh store)")
            setattr(d, key, value)
        s = pipe.sampling
        if s.mode != "window" or s.observed_frames != s.past_frames * s.dense_stride:
            raise UserError(f"{pipe.source_file or pipe.dataset.name}: LeRobot windows need sampling.mode = \"window\" and observed_frames = "
                            f"past_frames x dense_stride ({s.past_frames} x {s.dense_stride} = {s.past_frames * s.dense_stride}), "
                            f"got {s.mode!r} and {s.observed_frames}: the observed block is the window's first past_frames frames")

    def walk(self, root: Path) -> list[dict]:
        pipe = self.pipeline()
        meta = self.meta if self.meta is not None and self.meta.root == Path(root) else LeRobotMeta(root)
        s = pipe.sampling
        window = (s.past_frames + s.future_frames) * s.dense_stride  # frames a window spans
        stride = s.window_stride or window
        splits = meta.own_splits()
        self.split_by = "table" if splits else "group"
        rows = []
        for ep in meta.episodes:
            e = int(ep["episode_index"])
            video, start_time = meta.video_file(ep, pipe.dataset.camera)
            tasks = ep.get("tasks") or []
            task = str(tasks[0]) if len(tasks) else meta.tasks.get(int(ep.get("task_index", -1)), "")
            for w in range(max(0, (int(ep["length"]) - window) // stride + 1)):
                extra = {"episode": e, "start": w * stride, "length": window, "data": meta.data_file(ep),
                         "video_start": start_time, "fps": meta.fps, "task": task}
                row = {"sample_id": f"episode_{e:06d}/w{w:03d}", "video": video, "group": f"episode_{e:06d}",
                       "label": -1, "annotation": "", "extra": json.dumps(extra)}
                if e in splits:
                    row["split"] = splits[e]
                rows.append(row)
        if not rows:
            raise UserError(f"{root}: no episode has {window} frames ((sampling.past_frames + future_frames) x dense_stride); "
                            f"{len(meta.episodes)} episodes, the longest {max((int(e['length']) for e in meta.episodes), default=0)}")
        return rows

    @staticmethod
    def _extra(row: dict) -> dict:
        return json.loads(row["extra"])

    def _rows(self, row: dict, root: Path) -> dict[str, np.ndarray]:
        """The episode's frame rows inside this window, in frame order: column -> [window, ...]."""
        x = self._extra(row)
        table = _frames_table(str(root / confined(root, x["data"], f"manifest row {row['sample_id']}: extra.data")))
        mine = np.flatnonzero(table["episode_index"] == x["episode"])
        mine = mine[np.argsort(table["frame_index"][mine], kind="stable")]
        if len(mine) < x["start"] + x["length"]:
            raise SampleError(f"{root / x['data']}: episode {x['episode']} has {len(mine)} frame rows, the episode "
                              f"metadata and the window need {x['start'] + x['length']}")
        take = mine[x["start"]:x["start"] + x["length"]]
        if "timestamp" in table:
            stamps = table["timestamp"].astype(np.float64)[take]
            if len(stamps) > 1 and not (np.diff(stamps) > 0).all():
                bad = int(np.flatnonzero(np.diff(stamps) <= 0)[0])
                raise SampleError(f"{root / x['data']}: episode {x['episode']}'s timestamps do not increase with "
                                  f"frame_index (frame {x['start'] + bad}: {stamps[bad]:.4f} s, then {stamps[bad + 1]:.4f} s)")
        return {k: v[take] for k, v in table.items()}

    def num_frames(self, row: dict, root: Path) -> tuple[int, float]:
        x = self._extra(row)
        return int(x["length"]), float(x["fps"])

    def frames(self, row: dict, root: Path, indices: np.ndarray) -> np.ndarray:
        x = self._extra(row)
        video = self.video_path(row, root)
        fps = _video_fps(str(video))
        if fps and abs(fps - float(x["fps"])) > 0.01 * float(x["fps"]):
            raise SampleError(f"{video}: the video runs at {fps:g} fps, the dataset's info.json says {float(x['fps']):g}; "
                              "frames addressed by timestamp would be the wrong ones (fix info.json's fps)")
        times = x["video_start"] + self._rows(row, root)["timestamp"].astype(np.float64)[np.asarray(indices)]
        return read_at_times(video, times, tolerance=0.25 / float(x["fps"]))

    def target_specs(self, pipe: Pipeline) -> dict[str, TargetSpec]:
        n = pipe.sampling.past_frames + pipe.sampling.future_frames
        d = pipe.dataset
        if not d.action_dim:
            raise UserError("the lerobot pipeline's dataset.action_dim is unresolved (build from the dataset's folder)")
        skip = pipe.sampling.dense_stride  # each sampled frame carries the actions to the next one
        specs = {"actions": TargetSpec((n, d.action_dim * skip), "float32", ("frame", "action_dim"))}
        if d.state_dim:
            specs["state"] = TargetSpec((n, d.state_dim), "float32", ("frame", "state_dim"))
        return specs

    def targets(self, row: dict, root: Path, clip: SampledClip, pipe: Pipeline) -> dict[str, np.ndarray]:
        rows = self._rows(row, root)
        idx = np.concatenate([clip.past, clip.future])
        skip = pipe.sampling.dense_stride
        out = {}
        for name, key, width in (("actions", pipe.dataset.action_key, pipe.dataset.action_dim),
                                 ("state", pipe.dataset.state_key, pipe.dataset.state_dim)):
            if not width:
                continue
            if key not in rows:
                raise SampleError(f"{root / self._extra(row)['data']}: no column {key!r}")
            where = f"{root / self._extra(row)['data']}: episode {self._extra(row)['episode']}"
            # with a frame skip k, each sampled frame's actions are the k from it to the next, checked like any
            taken = (idx[:, None] + np.arange(skip)).ravel() if name == "actions" else idx
            try:
                arr = np.stack([np.asarray(v, np.float32).reshape(-1) for v in rows[key][taken]])  # [rows, width]
            except (TypeError, ValueError) as e:
                raise SampleError(f"{where}: {key} is not a float vector per frame ({e})") from None
            if arr.shape[1] != width:
                raise SampleError(f"{where}: {key} has {arr.shape[1]} values per frame, info.json's features say "
                                  f"{width} (fix info.json's shape, or the data)")
            if not np.isfinite(arr).all():
                raise SampleError(f"{where}: {key} holds non-finite values (frame {int(taken[np.flatnonzero(~np.isfinite(arr).all(1))[0]])})")
            out[name] = arr.reshape(len(idx), -1)  # [frames, width], or [frames, k * width] with a frame skip
        return out
