"""EgoDex: <split>/<task>/<n>.mp4 with <n>.hdf5 beside it, 1920x1080 at 30 Hz.

HDF5: transforms/<joint> (T, 4, 4) world-frame poses in metres (ARKit, y up), transforms/camera
(T, 4, 4) camera-to-world, camera/intrinsic (3, 3), confidences/<joint> (T,), attributes such as
task, description, llm_description. Targets: the paper's 52 joints (JOINTS, right hand first) at
every dense frame in the world frame (`trajectory`) and in that frame's own camera frame
(`trajectory_camera`, the paper's and the release's quantity: the future camera poses are used for this
label only), their confidences, the camera poses of the observed frames only (never the future's) and
the intrinsics. Splits are grouped by task.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..formats.pipeline import Pipeline
from ..formats.video import probe
from ..infra.errors import SampleError, UserError
from ..store.schema import TargetSpec
from .base import DatasetAdapter, to_camera_frame
from .sampling import SampledClip

FINGERS = ("LittleFinger", "RingFinger", "MiddleFinger", "IndexFinger")
FINGER_PARTS = ("Metacarpal", "Knuckle", "IntermediateBase", "IntermediateTip", "Tip")
THUMB_PARTS = ("Knuckle", "IntermediateBase", "IntermediateTip", "Tip")


def hand_joints(side: str) -> list[str]:
    return ([f"{side}{f}{p}" for f in FINGERS for p in FINGER_PARTS] + [f"{side}Thumb{p}" for p in THUMB_PARTS]
            + [f"{side}Hand", f"{side}Forearm"])


JOINTS = hand_joints("right") + hand_joints("left")  # 52, the paper's order
assert len(JOINTS) == 52 and JOINTS[25] == "rightForearm" and JOINTS[51] == "leftForearm"


def _read(f, key: str, row: dict) -> np.ndarray:
    if key not in f:
        raise SampleError(f"{row['annotation']}: missing '{key}'")
    return np.asarray(f[key])


class EgoDexAdapter(DatasetAdapter):
    name = "egodex"
    split_by = "group"
    group_name = "task"

    def walk(self, root: Path) -> list[dict]:
        import h5py

        root = Path(root)
        rows = []
        for mp4 in sorted(root.glob("*/*/*.mp4")):
            h5 = mp4.with_suffix(".hdf5")
            if not h5.is_file():
                raise UserError(f"{mp4}: no {h5.name} beside it (EgoDex pairs every video with an HDF5)")
            extra = {}
            try:
                with h5py.File(h5, "r") as f:
                    for k in ("llm_description", "description"):
                        if k in f.attrs:
                            v = f.attrs[k]
                            extra["description"] = v.decode() if isinstance(v, bytes) else str(v)
                            break
            except OSError:
                pass  # unreadable: recorded as this sample's failure at build time
            split, task = mp4.parent.parent.name, mp4.parent.name
            rows.append({"sample_id": f"{split}/{task}/{mp4.stem}", "video": str(mp4.relative_to(root)),
                         "annotation": str(h5.relative_to(root)), "group": task, "label": -1,
                         "extra": json.dumps(extra)})
        if not rows:
            raise UserError(f"{root}: no <split>/<task>/<n>.mp4 found (is this EgoDex?)")
        return rows

    def num_frames(self, row: dict, root: Path) -> tuple[int, float]:
        """Frames of the annotation; a video shorter than its annotation is a failure."""
        import h5py

        n_video, fps, _, _ = probe(self.video_path(row, root))
        try:
            with h5py.File(root / row["annotation"], "r") as f:
                n_annot = _read(f, "transforms/camera", row).shape[0]
        except OSError as e:
            raise SampleError(f"{row['annotation']}: cannot read HDF5 ({e})") from None
        if n_video < n_annot:
            raise SampleError(f"{row['video']}: video has {n_video} frames, shorter than its annotation ({n_annot})")
        return n_annot, fps

    def target_specs(self, pipe: Pipeline):
        s = pipe.sampling
        n = s.past_frames + s.future_frames
        joints = ("frame", "joint", "xyz")
        return {"trajectory": TargetSpec((n, 52, 3), "float32", joints),
                "trajectory_camera": TargetSpec((n, 52, 3), "float32", joints),
                "confidence": TargetSpec((n, 52), "float32", ("frame", "joint")),
                "camera_past": TargetSpec((s.past_frames, 4, 4), "float32", ("past_frame", "pose_row", "pose_col")),
                "intrinsics": TargetSpec((3, 3), "float32", ("k_row", "k_col"))}

    def targets(self, row: dict, root: Path, clip: SampledClip, pipe: Pipeline):
        import h5py

        idx = np.concatenate([clip.past, clip.future])
        try:
            with h5py.File(root / row["annotation"], "r") as f:
                traj = np.stack([_read(f, f"transforms/{j}", row)[idx, :3, 3] for j in JOINTS], axis=1)  # [T, 52, 3]
                conf = np.stack([_read(f, f"confidences/{j}", row)[idx] for j in JOINTS], axis=1)  # [T, 52]
                cam_all = _read(f, "transforms/camera", row)[idx]  # [T, 4, 4] camera-to-world
                cam = cam_all[:len(clip.past)]  # stored as an input: the observed frames only
                intr = _read(f, "camera/intrinsic", row)
        except OSError as e:
            raise SampleError(f"{row['annotation']}: cannot read HDF5 ({e})") from None
        bad = ~np.isfinite(traj).all(-1)
        if bad.any():
            t, j = np.argwhere(bad)[0]
            raise SampleError(f"{row['annotation']}: non-finite pose of {JOINTS[j]} at frame {int(idx[t])}")
        if not (np.isfinite(cam_all).all() and np.isfinite(intr).all()):
            raise SampleError(f"{row['annotation']}: non-finite camera pose or intrinsics")
        world_to_cam = np.linalg.inv(cam_all.astype(np.float64))  # [T, 4, 4]
        return {"trajectory": traj.astype(np.float32),
                "trajectory_camera": to_camera_frame(traj.astype(np.float64), world_to_cam).astype(np.float32),
                "confidence": conf.astype(np.float32),
                "camera_past": cam.astype(np.float32), "intrinsics": intr.astype(np.float32)}
