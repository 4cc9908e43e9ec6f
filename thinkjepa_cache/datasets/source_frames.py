"""A stored sample's frames read back from its source video, through the frame numbers the store
recorded (frames/past, frames/future, frames/vlm): what `inspect --sample` and `thinkjepa-train render`
draw on. The store keeps paths relative to the dataset root, so the root (and the manifest, found as the
build finds it; the adapters read its rows: EgoExo4D maps frame numbers through its annotation) is named
again here."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..infra.errors import UserError
from ..store import Store
from . import get_adapter
from .manifest import load_rows


class SourceFrames:
    """Frames of a store's samples from the dataset folder they were built from."""

    def __init__(self, store: Store, root: str | Path | None = None, manifest: str | Path | None = None):
        header = store.header
        if header.pipeline is None:
            raise UserError(f"{store.location}: the store records no pipeline, so its source videos cannot be found")
        pipe = header.pipeline
        root = Path(root) if root else pipe.default_root()
        if not root.is_dir():
            raise UserError(f"dataset folder {root} not found: pass --root, the folder {store.location} was built "
                            f"from (or set {pipe.root_env_var()})")
        self.root, rows = load_rows(pipe, root, Path(manifest) if manifest else None, simulate_ok=False)  # as the build
        self.rows = {r["sample_id"]: r for r in rows}
        self.adapter = get_adapter(pipe.dataset.adapter)
        self.store = store
        self.sample_id = store.strings("sample_id")
        self.source = store.strings("source")

    def row(self, i: int) -> dict:
        sid = str(self.sample_id[i])
        row = self.rows.get(sid)
        if row is None:
            raise UserError(f"sample {i} ({sid}) is not in the manifest of {self.root}: pass the manifest the store was built from")
        if row["video"] != self.source[i]:
            raise UserError(f"sample {i} ({sid}): the manifest names {row['video']}, the store {self.source[i]}; "
                            "pass the manifest the store was built from")
        return row

    def dense_numbers(self, i: int) -> np.ndarray:
        """The sample's dense frame numbers, observed then future: [past_frames + future_frames]."""
        return np.concatenate([self.store.read("frames/past", i), self.store.read("frames/future", i)]).astype(np.int64)

    def read(self, i: int, numbers: np.ndarray) -> np.ndarray:
        """RGB frames [len(numbers), H, W, 3] uint8 of sample i at the given source frame numbers."""
        numbers = np.asarray(numbers, np.int64)
        order = np.argsort(numbers, kind="stable")
        frames = self.adapter.frames(self.row(i), self.root, numbers[order])
        out = np.empty_like(frames)
        out[order] = frames
        return out
