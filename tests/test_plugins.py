"""A dataset adapter as a plug-in: a distribution with a `thinkjepa.datasets` entry point (here written
on PYTHONPATH, as pip would install it) makes `--dataset clip-labels` work for manifest, build and
fit, and `manifest --list` say where it comes from; no project file knows it."""

from __future__ import annotations

import pytest

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

from datautil import video

pytestmark = pytest.mark.integration

PLUGINS = Path(__file__).parent / "plugins"


def install(site: Path, entry: str = "clip-labels = clip_labels:ClipLabelsAdapter") -> dict:
    dist = site / "clip_labels-0.1.dist-info"
    dist.mkdir(parents=True, exist_ok=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: clip-labels\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[thinkjepa.datasets]\n{entry}\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(PLUGINS)])}


def cli(tool: str, *args, env) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / tool
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, env=env, timeout=600)


def test_a_plugin_adapter_builds_and_trains(tmp_path, tiny_models):
    env = install(tmp_path / "site")
    env["THINKJEPA_HOME"] = os.environ["THINKJEPA_HOME"]  # the session's tiny models
    root = tmp_path / "clips"
    with open(tmp_path / "labels.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["clip", "label"])
        for i in range(16):
            video(root / f"batch{i % 2}" / f"clip{i:02d}.mp4", 40, i)
            w.writerow([f"clip{i:02d}.mp4", i % 2])
    (tmp_path / "labels.csv").rename(root / "labels.csv")
    r = cli("thinkjepa-cache", "manifest", "--list", env=env)
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if x.startswith("clip-labels"))
    assert "plug-in clip_labels:ClipLabelsAdapter (clip-labels 0.1)" in line and "clip-labels.toml" in line
    r = cli("thinkjepa-cache", "manifest", "--dataset", "clip-labels", "--root", root, env=env)
    assert r.returncode == 0, r.stderr
    store = tmp_path / "clips.zarr"
    r = cli("thinkjepa-cache", "build", "--dataset", "clip-labels", "--root", root, "--store", store, "--no-progress",
            "--decode-workers", "0", env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    r = cli("thinkjepa-train", "fit", "--store", store, "--out", tmp_path / "run", "--epochs", "1", "--dim", "32",
            "--depth", "2", "--heads", "2", "--no-progress", env=env)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "run" / "config.json").read_text())["task"] == "contact"
    r = cli("thinkjepa-cache", "build", "--dataset", "clip-label", "--root", root, "--store", tmp_path / "x.zarr", env=env)
    assert r.returncode == 2 and "unknown dataset 'clip-label'" in r.stderr and "clip-labels" in r.stderr


def test_a_broken_plugin_is_one_line(tmp_path):
    for entry, msg in (("clip-labels = no_such_module:X", "dataset plug-in clip-labels (no_such_module:X) failed to import"),
                       ("clip-labels = csv:DictReader", "not a DatasetAdapter subclass"),
                       ("physion = clip_labels:ClipLabelsAdapter", "is a built-in adapter's")):
        env = install(tmp_path / entry.split()[0] / entry.split(":")[-1], entry)
        r = cli("thinkjepa-cache", "manifest", "--list", env=env)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
