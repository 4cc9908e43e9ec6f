"""A dataset adapter written outside thinkjepa, as a third-party package would: any folder of .mp4 clips
with a labels.csv (clip file name, 0/1 label) for a binary readout. tests/test_plugins.py installs it
as a distribution with a `thinkjepa.datasets` entry point; no project file names it."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from thinkjepa_cache.datasets.base import DatasetAdapter
from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.store.schema import TargetSpec


class ClipLabelsAdapter(DatasetAdapter):
    name = "clip-labels"
    pipeline_file = Path(__file__).with_name("clip-labels.toml")

    def walk(self, root: Path) -> list[dict]:
        labels_file = Path(root) / "labels.csv"
        if not labels_file.is_file():
            raise UserError(f"{root}: no labels.csv (columns: clip, label)")
        with open(labels_file, newline="") as f:
            labels = {r["clip"]: int(r["label"]) for r in csv.DictReader(f)}
        return [{"sample_id": mp4.stem, "video": str(mp4.relative_to(root)), "group": "all", "label": labels[mp4.name]}
                for mp4 in sorted(Path(root).rglob("*.mp4"))]

    def target_specs(self, pipe):
        return {"contact": TargetSpec((), "int8", ())}

    def targets(self, row, root, clip, pipe):
        return {"contact": np.asarray(row["label"], dtype=np.int8)}
