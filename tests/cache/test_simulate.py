"""The simulated Physion-style dataset: layout, balance, decodability, determinism, engine-true labels."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

from thinkjepa_cache.datasets.physion import read_labels_csv
from thinkjepa_cache.formats.video import probe, read_frames
from thinkjepa_cache.simulate.dataset import SimOptions, simulate_dataset
from thinkjepa_cache.simulate.engine import run_trial

pytestmark = pytest.mark.integration


def _digest(root):
    """Bytes of every file, except mp4s, whose decoded frames stand in for them (see docs/simulate.md)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            data = read_frames(p, np.arange(probe(p)[0])).tobytes() if p.suffix == ".mp4" else p.read_bytes()
            out[str(p.relative_to(root))] = hashlib.sha256(data).hexdigest()
    return out


def test_layout_balance_and_decodable(sim_root):
    labels = read_labels_csv(sim_root / "labels.csv")
    assert len(labels) == 24
    assert 0.35 <= np.mean(list(labels.values())) <= 0.65
    for scen in ("Collide", "Roll", "Drop", "Dominoes", "Support", "Contain"):
        vids = sorted((sim_root / scen / "mp4s-redyellow").glob("*.mp4"))
        assert len(vids) == 4
        scen_labels = [labels[v.stem] for v in vids]
        assert sum(scen_labels) == 2  # balanced per scenario
        for v in vids:
            n, fps, h, w = probe(v)
            assert (n, fps, h, w) == (48, 30.0, 64, 64)
            assert read_frames(v, np.arange(48)).shape == (48, 64, 64, 3)


def test_same_seed_gives_identical_files(sim_root, tmp_path):
    # a second run of the CLI, as a user would; in a fresh process (see docs/simulate.md on x264)
    again = tmp_path / "again"
    subprocess.run([sys.executable, "-m", "thinkjepa_cache", "simulate", "--out", str(again), "--per-scenario", "4",
                    "--seed", "0", "--no-progress"], check=True, capture_output=True)
    assert _digest(again) == _digest(sim_root)


def test_the_seed_draws_new_trials_in_the_same_layout(tmp_path):
    """Another seed: the same files, labels and balance, but every trial's parameters are drawn anew
    (and its video differs), each still labelled by the engine."""
    a, b = tmp_path / "a", tmp_path / "b"
    simulate_dataset(a, SimOptions(scenarios=["collide"], per_scenario=2, seed=0))
    simulate_dataset(b, SimOptions(scenarios=["collide"], per_scenario=2, seed=1))
    da, db = _digest(a), _digest(b)
    assert da.keys() == db.keys()
    assert read_labels_csv(a / "labels.csv") == read_labels_csv(b / "labels.csv")  # trial names and balance kept
    sides = sorted(p.relative_to(a) for p in a.rglob("contacts/*.json"))
    assert len(sides) == 2
    for rel in sides:
        ma, mb = json.loads((a / rel).read_text()), json.loads((b / rel).read_text())
        assert ma["params"] != mb["params"], rel
        assert run_trial(mb["params"], mb["frames"], mb["fps"]).label == mb["label"]
    videos = [k for k in da if k.endswith(".mp4")]
    assert videos and all(da[k] != db[k] for k in videos)


@pytest.mark.parametrize("scenario", ["Collide", "Roll", "Drop", "Dominoes", "Support", "Contain"])
def test_labels_agree_with_the_engine(sim_root, scenario):
    labels = read_labels_csv(sim_root / "labels.csv")
    for side in sorted((sim_root / scenario / "contacts").glob("*.json")):
        meta = json.loads(side.read_text())
        res = run_trial(meta["params"], meta["frames"], meta["fps"])
        assert res.label == meta["label"] == labels[meta["trial"]]
        assert res.first_contact_frame == meta["first_contact_frame"]
        assert res.contact_frames.astype(int).tolist() == meta["contact_frames"]
        assert (meta["first_contact_frame"] >= 0) == meta["label"]


def test_simulate_refuses_non_empty_folder(cache_cli, tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code, _, err = cache_cli("simulate", "--out", out, "--per-scenario", "1", "--scenarios", "drop")
    assert code == 2
    assert "not empty" in err and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert not (tmp_path / "d.partial").exists()
    # --overwrite replaces only a dataset simulate wrote (its simulate.json): the user's folder stays
    code, _, err = cache_cli("simulate", "--out", out, "--per-scenario", "2", "--scenarios", "drop", "--overwrite")
    assert code == 2 and "simulate did not write" in err and len(err.strip().splitlines()) == 1, err
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "mine"
    made = tmp_path / "made"
    assert cache_cli("simulate", "--out", made, "--per-scenario", "1", "--scenarios", "drop")[0] == 0
    code, out_text, _ = cache_cli("simulate", "--out", made, "--per-scenario", "2", "--scenarios", "drop", "--overwrite")
    assert code == 0 and "wrote 2 trials" in out_text and len(list((made / "Drop" / "mp4s-redyellow").iterdir())) == 2


def test_unknown_scenario_is_a_user_error(cache_cli, tmp_path):
    code, _, err = cache_cli("simulate", "--out", tmp_path / "x", "--scenarios", "drop,fly")
    assert code == 2 and "fly" in err
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.partial").exists()


def test_the_cue_dataset_marks_only_vlm_frames_and_reruns(cache_cli, tmp_path):
    """simulate --cue: the Physion layout with physion-sim's sampling, labels alternating, the cue on frames
    only the VLM samples; a rerun with the same options keeps it, other files in --out are refused."""
    import csv

    from thinkjepa_cache.datasets import resolve_pipeline
    from thinkjepa_cache.datasets.cue import cue_frames
    from thinkjepa_cache.formats.video import read_frames

    out = tmp_path / "cue"
    code, text, err = cache_cli("simulate", "--cue", "4", "--out", out)
    assert code == 0 and "wrote 4 cue trials" in text, err
    labels = dict(list(csv.reader((out / "labels.csv").open()))[1:])
    assert labels == {"cue_0000": "True", "cue_0001": "False", "cue_0002": "True", "cue_0003": "False"}
    marked = cue_frames(48, resolve_pipeline("physion-sim").sampling)
    pos = read_frames(out / "Cue" / "mp4s-redyellow" / "cue_0000.mp4", marked)
    neg = read_frames(out / "Cue" / "mp4s-redyellow" / "cue_0001.mp4", marked)
    assert pos[:, :8, :8].min() > 200 and neg[:, :8, :8].max() < 250  # the white square, on the positive only
    code, text, _ = cache_cli("simulate", "--cue", "4", "--out", out)
    assert code == 0 and "already holds these 4 cue trials" in text
    code, _, err = cache_cli("simulate", "--cue", "6", "--out", out)
    assert code == 2 and "not empty" in err
