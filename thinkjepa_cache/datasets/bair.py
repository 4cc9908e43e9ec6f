"""BAIR robot pushing (softmotion30_44k): TFRecords read without TensorFlow (datasets/tfrecord.py).

Layout: <root>/softmotion30_44k/{train,test}/traj_*.tfrecords (or <root>/{train,test}/...). One
manifest row per record; its byte offset goes into the row's `extra`. Per step i (0..29):
`{i}/image_aux1/encoded` (raw 64*64*3 uint8 bytes, not PNG), `{i}/action` float[4],
`{i}/endeffector_pos` float[3]. The test folder is the test split; train records are split train/val.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from ..formats.pipeline import Pipeline
from ..formats.tfrecord import parse_example, read_record, record_offsets
from ..infra.errors import SampleError, UserError
from ..store.schema import TargetSpec
from .base import DatasetAdapter
from .sampling import SampledClip

SIZE = 64
FPS = 10.0  # nominal rate of the pushing videos; only used for the VLM's frame timestamps
CAMERA = "image_aux1"


@functools.lru_cache(maxsize=8)
def _example(path: str, offset: int) -> dict:
    try:
        return parse_example(read_record(Path(path), offset))
    except SampleError as e:
        raise SampleError(f"{path} (record at byte {offset}): {e}") from None


def _steps(ex: dict) -> int:
    n = 0
    while f"{n}/{CAMERA}/encoded" in ex:
        n += 1
    return n


class BAIRAdapter(DatasetAdapter):
    name = "bair"
    split_by = "preset"

    def walk(self, root: Path) -> list[dict]:
        root = Path(root)
        base = root / "softmotion30_44k" if (root / "softmotion30_44k").is_dir() else root
        rows = []
        for split_dir in ("train", "test"):
            for path in sorted((base / split_dir).glob("traj_*.tfrecords")):
                offsets = record_offsets(path)
                for k, off in enumerate(offsets):
                    rows.append({"sample_id": f"{split_dir}/{path.stem}/{k:03d}", "video": str(path.relative_to(root)),
                                 "split": "test" if split_dir == "test" else "train", "group": split_dir, "label": -1,
                                 "annotation": "", "extra": json.dumps({"offset": off, "record": k})})
        if not rows:
            raise UserError(f"{root}: no softmotion30_44k/{{train,test}}/traj_*.tfrecords found (is this BAIR?)")
        return rows

    def _ex(self, row: dict, root: Path) -> dict:
        return _example(str(self.video_path(row, root)), int(json.loads(row["extra"])["offset"]))

    def num_frames(self, row: dict, root: Path) -> tuple[int, float]:
        return _steps(self._ex(row, root)), FPS

    def frames(self, row: dict, root: Path, indices: np.ndarray) -> np.ndarray:
        ex = self._ex(row, root)
        out = []
        for i in np.asarray(indices).tolist():
            key = f"{i}/{CAMERA}/encoded"
            if key not in ex or not ex[key]:
                raise SampleError(f"{row['sample_id']}: step {i}: no '{key}'")
            raw = ex[key][0]
            if len(raw) != SIZE * SIZE * 3:
                raise SampleError(f"{row['sample_id']}: step {i}: {key} has {len(raw)} bytes, expected {SIZE * SIZE * 3}")
            out.append(np.frombuffer(raw, np.uint8).reshape(SIZE, SIZE, 3))
        return np.stack(out)

    def target_specs(self, pipe: Pipeline):
        n = pipe.sampling.past_frames + pipe.sampling.future_frames
        return {"actions": TargetSpec((n, 4), "float32", ("frame", "action_dim")),
                "endeffector": TargetSpec((n, 3), "float32", ("frame", "xyz"))}

    def targets(self, row: dict, root: Path, clip: SampledClip, pipe: Pipeline):
        ex = self._ex(row, root)
        idx = np.concatenate([clip.past, clip.future]).tolist()
        out = {}
        for name, key, width in (("actions", "action", 4), ("endeffector", "endeffector_pos", 3)):
            rows = []
            for i in idx:
                v = ex.get(f"{i}/{key}")
                if v is None or len(v) != width:
                    raise SampleError(f"{row['sample_id']}: step {i}: '{i}/{key}' missing or not float[{width}]")
                rows.append(v)
            arr = np.asarray(rows, np.float32)
            if not np.isfinite(arr).all():
                raise SampleError(f"{row['sample_id']}: non-finite {key}")
            out[name] = arr
        return out
