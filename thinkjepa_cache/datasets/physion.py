"""Physion (v1), Physion v1.5 and the simulated Physion-style dataset: object-contact prediction (OCP).

v1 layout: <root>/<Scenario>/mp4s-redyellow/<trial>.mp4 with <root>/labels.csv (columns "", "ground truth
outcome", values True/False). Real stimulus videos may carry an "_img" suffix that labels.csv omits.
Readout sets with per-trial HDF5 (label = OR of frames/*/labels/target_contacting_zone) are read too.

v1.5 layout (the release physion_evaluator downloads): <root>/physion_mp4s/{train,test}/<stimulus>.mp4
with <root>/physion_mp4s/{train,test}/all_video_labels.json ({stimulus: {"label", "contact_frame_label"}});
the scenario comes from the stimulus name, and the release's test split is kept (val is carved from train).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..formats.pipeline import Pipeline
from ..infra.errors import SampleError, UserError
from ..store.schema import TargetSpec
from .base import DatasetAdapter
from .sampling import SampledClip

VIDEO_DIR = "mp4s-redyellow"
V15_DIR = "physion_mp4s"
V15_LABELS = "all_video_labels.json"
# stimulus-name keyword -> scenario, in the order tested: a "roll" name is roll even if it says collision
V15_SCENARIOS = (("roll", "roll"), ("collision", "collision"), ("collide", "collision"), ("drop", "drop"),
                 ("tower", "towers"), ("link", "link"), ("contain", "contain"), ("domino", "dominoes"))


def v15_scenario(stimulus: str) -> str | None:
    name = stimulus.lower()
    return next((scen for key, scen in V15_SCENARIOS if key in name), None)


def walk_v15(root: Path) -> list[dict]:
    """Physion v1.5's rows: scenario from the stimulus name, label and contact frame from the JSON."""
    import json

    rows = []
    for split in ("train", "test"):
        folder = root / V15_DIR / split
        if not folder.is_dir():
            raise UserError(f"{root / V15_DIR}: no {split}/ folder (Physion v1.5 has train/ and test/)")
        labels_file = folder / V15_LABELS
        try:
            labels = json.loads(labels_file.read_text())
        except (OSError, ValueError) as e:
            raise UserError(f"{labels_file}: cannot read the labels ({type(e).__name__}: {e})") from None
        for mp4 in sorted(folder.glob("*.mp4")):
            stem = mp4.stem[:-4] if mp4.stem.endswith("_img") else mp4.stem
            rec = labels.get(stem) if isinstance(labels, dict) else None
            if not isinstance(rec, dict) or "label" not in rec:
                raise UserError(f"{labels_file}: no label for stimulus '{stem}'")
            scenario = v15_scenario(stem)
            if scenario is None:
                raise UserError(f"{mp4}: no scenario in the stimulus name (expected one of "
                                f"{', '.join(sorted({s for _, s in V15_SCENARIOS}))})")
            rows.append({"sample_id": f"{split}/{stem}", "video": str(mp4.relative_to(root)), "group": scenario,
                         "label": int(bool(rec["label"])), "split": "test" if split == "test" else "",
                         "annotation": "", "extra": json.dumps({"contact_frame_label": rec.get("contact_frame_label")})})
    if not rows:
        raise UserError(f"{root / V15_DIR}: no train/*.mp4 or test/*.mp4 found")
    return rows


def read_labels_csv(path: Path) -> dict[str, bool]:
    """labels.csv -> {trial: outcome}; a bad file is a UserError naming the row."""
    out: dict[str, bool] = {}
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or len(rows[0]) < 2 or rows[0][1].strip() != "ground truth outcome":
        raise UserError(f"{path}: expected Physion's header ',ground truth outcome'")
    for i, r in enumerate(rows[1:], start=2):
        if len(r) < 2 or r[1].strip() not in ("True", "False"):
            raise UserError(f"{path}: line {i}: outcome must be True or False, got {r!r}")
        out[r[0].strip()] = r[1].strip() == "True"
    return out


def hdf5_label(path: Path) -> bool:
    """Readout-set label: any frame with labels/target_contacting_zone set."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            frames = f["frames"]
            return any(bool(np.asarray(frames[k]["labels"]["target_contacting_zone"]).any()) for k in frames)
    except (OSError, KeyError) as e:
        raise SampleError(f"{path}: cannot read Physion label ({type(e).__name__}: {e})") from None


class PhysionAdapter(DatasetAdapter):
    name = "physion"
    split_by = "preset-or-stratify"  # v1.5 keeps its test split (val from train); v1 is stratified
    group_name = "scenario"

    def walk(self, root: Path) -> list[dict]:
        root = Path(root)
        if (root / V15_DIR).is_dir():
            return walk_v15(root)
        labels_file = root / "labels.csv"
        labels = read_labels_csv(labels_file) if labels_file.is_file() else {}
        rows = []
        for scen in sorted(p for p in root.iterdir() if (p / VIDEO_DIR).is_dir()):
            for mp4 in sorted((scen / VIDEO_DIR).glob("*.mp4")):
                stem = mp4.stem[:-4] if mp4.stem.endswith("_img") else mp4.stem
                h5 = next((c for c in (scen / "hdf5" / f"{stem}.hdf5", scen / f"{stem}.hdf5") if c.is_file()), None)
                if stem in labels:
                    label = int(labels[stem])
                elif h5 is not None:
                    try:
                        label = int(hdf5_label(h5))
                    except SampleError:
                        label = -1  # unreadable: targets() reads it again and records the reason
                else:
                    raise UserError(f"{mp4}: no label for trial '{stem}' in {labels_file} and no per-trial HDF5")
                rows.append({"sample_id": f"{scen.name}/{stem}", "video": str(mp4.relative_to(root)),
                             "group": scen.name.lower(), "label": label,
                             "annotation": str(h5.relative_to(root)) if h5 else ""})
        if not rows:
            raise UserError(f"{root}: no <Scenario>/{VIDEO_DIR}/*.mp4 found (is this a Physion folder?)")
        return rows

    def target_specs(self, pipe: Pipeline):
        return {"contact": TargetSpec((), "int8", ())}

    def targets(self, row: dict, root: Path, clip: SampledClip, pipe: Pipeline):
        if row["label"] == -1 and row["annotation"]:
            return {"contact": np.asarray(hdf5_label(root / row["annotation"]), dtype=np.int8)}
        if row["label"] not in (0, 1):
            raise SampleError(f"{row['sample_id']}: contact label must be 0 or 1, got {row['label']}")
        return {"contact": np.asarray(row["label"], dtype=np.int8)}
