"""Your own videos: every clip under a folder (recursively) that PyAV decodes, any size, frame rate and
container, with an optional labels table beside them (docs/datasets.md, "Your own videos").

The table is `<root>/labels.csv`, `labels.jsonl` or `labels.parquet`, keyed by the clip's path relative
to the root (column `path`): `label` (0/1, the contact task's target), `split` (train/val/test; rows
without one are split by the pipeline's seeded ratios), `group` (a stratum; default the clip's
folder), and numeric columns named in the pipeline's `dataset.targets` (each stored as a float32
`targets/<name>`, for a task of your own). Without a table every clip is a sample with no label.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..infra.errors import SampleError, UserError
from ..store.schema import TargetSpec
from .base import DatasetAdapter

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v")
LABEL_TABLES = ("labels.csv", "labels.jsonl", "labels.parquet")


def read_table(path: Path) -> list[dict]:
    """The labels table's rows as dicts (CSV, JSONL or Parquet)."""
    try:
        if path.suffix == ".csv":
            import csv

            with open(path, newline="") as f:
                return [dict(r) for r in csv.DictReader(f)]
        if path.suffix == ".jsonl":
            return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        import pyarrow.parquet as pq

        return pq.read_table(path).to_pylist()
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: cannot read the labels table ({type(e).__name__}: {e})") from None


def labels_table(root: Path) -> tuple[Path, dict[str, dict]] | None:
    """(its path, rows by relative clip path), or None when the folder has no table."""
    found = [root / n for n in LABEL_TABLES if (root / n).is_file()]
    if not found:
        return None
    if len(found) > 1:
        raise UserError(f"{root}: more than one labels table ({', '.join(p.name for p in found)}); keep one")
    path = found[0]
    rows = read_table(path)
    if rows and "path" not in rows[0]:
        raise UserError(f"{path}: needs a 'path' column (each clip's path relative to {root}), has {sorted(rows[0])}")
    by_path: dict[str, dict] = {}
    for i, r in enumerate(rows):
        key = str(r["path"]).strip()
        if key in by_path:
            raise UserError(f"{path}: row {i + 1}: '{key}' is listed twice")
        by_path[key] = r
    return path, by_path


def as_label(value, where: str) -> int:
    if value is None or str(value).strip() == "":
        return -1
    try:
        f = float(value)
    except ValueError:
        raise UserError(f"{where}: label must be 0 or 1 (or empty), got {value!r}") from None
    v = int(f) if f in (0.0, 1.0) else None  # 0.9, 1.7, inf, nan: refused, never rounded into a class
    if v not in (0, 1):
        raise UserError(f"{where}: label must be 0 or 1 (or empty), got {value!r}")
    return v


class VideosAdapter(DatasetAdapter):
    name = "videos"
    split_by = "table"  # the table's split where it has one, the pipeline's seeded ratios for the rest

    def walk(self, root: Path) -> list[dict]:
        root = Path(root)
        clips = sorted(p for p in root.rglob("*") if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file())
        table = labels_table(root)
        if table is not None:
            path, by_path = table
            have = {c.relative_to(root).as_posix() for c in clips}
            missing = sorted(set(by_path) - have)
            if missing:
                raise UserError(f"{path}: {len(missing)} listed clip(s) not found under {root}: {missing[:3]}")
            clips = [c for c in clips if c.relative_to(root).as_posix() in by_path]  # the table says which clips
        if not clips:
            raise UserError(f"{root}: no video files ({', '.join(VIDEO_SUFFIXES)}) found")
        rows = []
        for clip in clips:
            rel = clip.relative_to(root).as_posix()
            rec = table[1][rel] if table is not None else {}
            where = f"{table[0]} ({rel})" if table is not None else rel
            split = str(rec.get("split") or "").strip()
            if split and split not in ("train", "val", "test"):
                raise UserError(f"{where}: split must be train, val or test, got {split!r}")
            extra = {k: rec[k] for k in rec if k not in ("path", "label", "split", "group")}
            rows.append({"sample_id": rel.rsplit(".", 1)[0], "video": rel, "split": split,
                         "group": str(rec.get("group") or clip.parent.relative_to(root).as_posix() or "."),
                         "label": as_label(rec.get("label"), where), "extra": json.dumps(extra, default=str)})
        return rows

    def target_specs(self, pipe):
        specs = {name: TargetSpec((), "float32", ()) for name in pipe.dataset.targets}
        if pipe.dataset.task == "contact":
            specs["contact"] = TargetSpec((), "int8", ())
        return specs

    def targets(self, row: dict, root: Path, clip, pipe) -> dict[str, np.ndarray]:
        out = {}
        if pipe.dataset.task == "contact":
            if row["label"] not in (0, 1) and not pipe.dataset.unlabelled:
                raise SampleError(f"{row['video']}: no 0/1 label in the labels table (the contact task needs one)")
            out["contact"] = np.asarray(row["label"], dtype=np.int8)  # -1: unknown (predict --videos only)
        extra = json.loads(row.get("extra") or "{}")
        for name in pipe.dataset.targets:
            try:
                value = float(extra[name])
            except (KeyError, TypeError, ValueError):
                raise SampleError(f"{row['video']}: no numeric '{name}' in the labels table") from None
            if not math.isfinite(value):
                raise SampleError(f"{row['video']}: '{name}' is {value}")
            out[name] = np.asarray(value, dtype=np.float32)
        return out
