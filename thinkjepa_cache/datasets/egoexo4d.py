"""EgoExo4D hand pose: take videos with 3D hand annotations, mapped onto EgoDex's 52-joint layout.

Layout: <root>/takes.json (list of {take_uid, take_name}), annotations in
<root>/annotations/ego_pose/{train,val}/hand/annotation/<take_uid>.json (frame number ->
[{"annotation3D": {joint: {x, y, z, num_views_for_3d}}}], world frame, metres), and the ego video
<root>/takes/<take_name>/frame_aligned_videos/aria*_214-1.mp4 (the Aria RGB stream).

Annotations are sparse, so a clip is sampled over the take's annotated frames: frame indices in
`frames/*` are positions in that list and `targets/frame_numbers` holds the video frame numbers.
Joint mapping (docs/datasets.md): {side}_wrist -> {side}Hand; {side}_{index,middle,ring,pinky}_{1..4}
-> Knuckle, IntermediateBase, IntermediateTip, Tip of Index/Middle/Ring/LittleFinger; {side}_thumb_{1..4}
-> Thumb Knuckle, IntermediateBase, IntermediateTip, Tip. Metacarpals and forearms have no EgoExo4D
joint and are masked. A joint triangulated from fewer than MIN_VIEWS views, or missing at a frame,
is masked as well (targets/trajectory_valid), as the EgoExo4D hand-pose baseline leaves such joints
out of its metrics.

Camera poses: <root>/annotations/ego_pose/{train,val}/camera_pose/<take_uid>.json, read as
{camera name: {"camera_extrinsics": ...}} with the Aria camera's (the key starting with "aria")
extrinsics given per frame number as a 3x4 world-to-camera matrix [R | t]. They make
`trajectory_camera`, each frame's joints in its own camera frame (the default training target); a
take without them, or without the pose of a sampled frame, is a recorded failure.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from ..formats.pipeline import Pipeline
from ..formats.video import probe, read_frames
from ..infra.errors import SampleError, UserError
from ..store.schema import TargetSpec
from .base import DatasetAdapter, to_camera_frame
from .egodex import JOINTS
from .sampling import SampledClip

MIN_VIEWS = 2
_FINGERS = {"index": "IndexFinger", "middle": "MiddleFinger", "ring": "RingFinger", "pinky": "LittleFinger"}
_PARTS = ("Knuckle", "IntermediateBase", "IntermediateTip", "Tip")


def joint_map() -> dict[str, int]:
    """EgoExo4D joint name -> index in the 52-joint layout (42 of the 52 are covered)."""
    out = {}
    for side in ("right", "left"):
        out[f"{side}_wrist"] = JOINTS.index(f"{side}Hand")
        for k, part in enumerate(_PARTS, start=1):
            out[f"{side}_thumb_{k}"] = JOINTS.index(f"{side}Thumb{part}")
            for short, name in _FINGERS.items():
                out[f"{side}_{short}_{k}"] = JOINTS.index(f"{side}{name}{part}")
    return out


MAP = joint_map()


@functools.lru_cache(maxsize=8)
def _annotation(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame numbers [F], positions [F, 52, 3], valid [F, 52]) of one take, sorted by frame."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SampleError(f"{path}: cannot read annotation ({type(e).__name__}: {e})") from None
    if not isinstance(raw, dict) or not raw:
        raise SampleError(f"{path}: expected a non-empty object of frame number -> annotation")
    frames = sorted(int(k) for k in raw)
    pos = np.zeros((len(frames), 52, 3), np.float32)
    valid = np.zeros((len(frames), 52), bool)
    for f_i, fr in enumerate(frames):
        entry = raw[str(fr)]
        entry = entry[0] if isinstance(entry, list) and entry else entry
        joints = (entry or {}).get("annotation3D") if isinstance(entry, dict) else None
        if joints is None:
            raise SampleError(f"{path}: frame {fr} has no 'annotation3D'")
        for name, j in joints.items():
            if name not in MAP:
                continue
            xyz = np.array([j.get("x", np.nan), j.get("y", np.nan), j.get("z", np.nan)], np.float32)
            ok = np.isfinite(xyz).all() and int(j.get("num_views_for_3d", MIN_VIEWS)) >= MIN_VIEWS
            pos[f_i, MAP[name]] = np.where(np.isfinite(xyz), xyz, 0.0)
            valid[f_i, MAP[name]] = ok
    return np.asarray(frames), pos, valid


def aria_extrinsics(annotation: Path, numbers: np.ndarray) -> np.ndarray:
    """World-to-camera [T, 3, 4] of the Aria camera at the given frame numbers, from the take's
    camera_pose file beside the hand annotation folder; a SampleError names what is missing."""
    path = annotation.parent.parent.parent / "camera_pose" / annotation.name
    try:
        poses = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SampleError(f"{path}: cannot read camera poses ({type(e).__name__}: {e})") from None
    aria = next((v for k, v in sorted(poses.items()) if k.lower().startswith("aria") and isinstance(v, dict)), None)
    if aria is None or not isinstance(aria.get("camera_extrinsics"), dict):
        raise SampleError(f"{path}: no Aria camera with per-frame 'camera_extrinsics'")
    out = []
    for fr in numbers.tolist():
        m = aria["camera_extrinsics"].get(str(fr))
        if m is None:
            raise SampleError(f"{path}: no Aria camera pose at frame {fr}")
        m = np.asarray(m, np.float64)
        if m.shape != (3, 4) or not np.isfinite(m).all():
            raise SampleError(f"{path}: the Aria camera pose at frame {fr} is not a finite 3x4 matrix")
        out.append(m)
    return np.stack(out)


class EgoExo4DAdapter(DatasetAdapter):
    name = "egoexo4d"
    split_by = "preset"  # EgoExo4D's val annotations are the test set; train is split train/val

    def walk(self, root: Path) -> list[dict]:
        root = Path(root)
        takes_file = root / "takes.json"
        if not takes_file.is_file():
            raise UserError(f"{root}: no takes.json (is this an EgoExo4D download?)")
        names = {t["take_uid"]: t["take_name"] for t in json.loads(takes_file.read_text())}
        rows = []
        for split in ("train", "val"):
            for ann in sorted((root / "annotations/ego_pose" / split / "hand/annotation").glob("*.json")):
                uid = ann.stem
                if uid not in names:
                    raise UserError(f"{ann}: take {uid} is not in {takes_file}")
                vids = sorted((root / "takes" / names[uid] / "frame_aligned_videos").glob("aria*_214-1.mp4"))
                if not vids:
                    raise UserError(f"{root / 'takes' / names[uid]}: no frame_aligned_videos/aria*_214-1.mp4 (ego RGB)")
                rows.append({"sample_id": uid, "video": str(vids[0].relative_to(root)), "annotation": str(ann.relative_to(root)),
                             "split": "test" if split == "val" else "train", "group": names[uid], "label": -1})
        if not rows:
            raise UserError(f"{root}: no annotations/ego_pose/{{train,val}}/hand/annotation/*.json found")
        return rows

    def _ann(self, row: dict, root: Path):
        return _annotation(str(root / row["annotation"]))

    def num_frames(self, row: dict, root: Path) -> tuple[int, float]:
        frames, _, _ = self._ann(row, root)
        n_video, fps, _, _ = probe(self.video_path(row, root))
        if frames[-1] >= n_video:
            raise SampleError(f"{row['video']}: video has {n_video} frames, its annotation reaches frame {frames[-1]}")
        return len(frames), fps

    def frames(self, row: dict, root: Path, indices: np.ndarray) -> np.ndarray:
        numbers = self._ann(row, root)[0][np.asarray(indices)]
        return read_frames(self.video_path(row, root), numbers)

    def target_specs(self, pipe: Pipeline):
        n = pipe.sampling.past_frames + pipe.sampling.future_frames
        joints = ("frame", "joint", "xyz")
        return {"trajectory": TargetSpec((n, 52, 3), "float32", joints),
                "trajectory_camera": TargetSpec((n, 52, 3), "float32", joints),
                "trajectory_valid": TargetSpec((n, 52), "bool", ("frame", "joint")),
                "frame_numbers": TargetSpec((n,), "int32", ("frame",))}

    def targets(self, row: dict, root: Path, clip: SampledClip, pipe: Pipeline):
        frames, pos, valid = self._ann(row, root)
        idx = np.concatenate([clip.past, clip.future])
        if not valid[clip.future].any():
            raise SampleError(f"{row['sample_id']}: no valid joint in the future window")
        numbers = frames[idx]
        extr = aria_extrinsics(root / row["annotation"], numbers)  # [T, 3, 4] world -> camera
        return {"trajectory": pos[idx], "trajectory_camera": to_camera_frame(pos[idx].astype(np.float64), extr).astype(np.float32),
                "trajectory_valid": valid[idx], "frame_numbers": numbers.astype(np.int32)}
