"""What a dataset adapter provides: a manifest walker, the video of a sample, and its targets.

Adapters know nothing of models. Targets are numpy arrays with fixed per-sample shapes declared by
`target_specs`, so the store can allocate them before any sample is read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..formats.pipeline import Pipeline
from ..formats.video import probe, read_frames
from ..infra.errors import UserError
from ..infra.paths import resolve_within
from ..store.schema import TargetSpec
from .sampling import SampledClip


def confined(root: Path, rel: str, what: str) -> str:
    """`rel` (a path a dataset's own metadata names) if it resolves, symlinks and '..' followed, to a place
    inside `root`; else one line naming who named it. A downloaded dataset is untrusted input, like a manifest."""
    path, allowed = resolve_within(rel, root, [root])
    if not allowed:
        raise UserError(f"{what}: path '{rel}' resolves to {path}, outside the dataset root {Path(root).resolve()}; "
                        "a dataset's files must lie inside its root")
    return rel


class DatasetAdapter:
    """Base adapter: one video per manifest row, no targets."""

    name = "base"
    split_by = "stratify"  # "group": whole groups go to one split; "preset": walk() sets test rows
    group_name = "group"  # what the manifest's group is, for `eval --by` (Physion: scenario, EgoDex: task)
    pipe: Pipeline | None = None
    walk_is_cheap = False  # walk reads metadata only: a manifest in the root is checked against it (manifest.check_current)

    def resolve(self, pipe: Pipeline, root: Path) -> None:
        """Called once the dataset's folder is known, before `walk`: keep the pipeline, and fill in what the
        dataset itself says (LeRobot: camera, action and state widths), in place, so the store records it."""
        self.pipe = pipe

    def pipeline(self) -> Pipeline:
        if self.pipe is None:
            raise RuntimeError(f"{type(self).__name__}.walk needs resolve(pipe, root) first")
        return self.pipe

    def walk(self, root: Path) -> list[dict]:
        """Manifest rows (without split) for everything found under root."""
        raise NotImplementedError

    def video_path(self, row: dict, root: Path) -> Path:
        return root / row["video"]

    def frames(self, row: dict, root: Path, indices: np.ndarray) -> np.ndarray:
        """RGB frames [len(indices), H, W, 3] uint8 at sorted indices; a SampleError names what failed."""
        return read_frames(self.video_path(row, root), indices)

    def num_frames(self, row: dict, root: Path) -> tuple[int, float]:
        """(frames, fps) the sampling is computed over; by default the video's own count."""
        n, fps, _, _ = probe(self.video_path(row, root))
        return n, fps

    def target_specs(self, pipe: Pipeline) -> dict[str, TargetSpec]:
        """name -> per-sample shape, dtype and dimension names of the arrays under targets/."""
        return {}

    def targets(self, row: dict, root: Path, clip: SampledClip, pipe: Pipeline) -> dict[str, np.ndarray]:
        return {}


def to_camera_frame(points: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    """Joints [T, J, 3] in the world frame -> each frame's own camera frame, with per-frame rigid maps
    [T, 3 or 4, 4] (rows [R | t]): p_cam = R p + t. A target only: it needs the future frames' camera
    poses, which are labels and never reach a model."""
    r, t = world_to_camera[:, :3, :3], world_to_camera[:, :3, 3]  # [T, 3, 3], [T, 3]
    return np.einsum("tij,tkj->tki", r, points) + t[:, None, :]  # [T, J, 3]
