"""thinkjepa-train on a store built by stage one: fit, eval, predict, rollout, tabulate, and clear errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from conftest import run_main

pytestmark = pytest.mark.integration


@pytest.fixture
def train_cli(capsys):
    from thinkjepa_train.cli import main

    return lambda *args: run_main(main, list(args), capsys)


def test_fit_eval_predict_rollout_tabulate_on_the_simulated_store(sim_store, tmp_path, train_cli):
    run = tmp_path / "runs" / "film"
    code, out, err = train_cli("fit", "--store", sim_store, "--epochs", "10", "--out", run, "--no-progress")
    assert code == 0, err
    assert "task contact" in out  # the task comes from the store's dataset
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in rows if r["kind"] == "train"]
    assert train[-1]["loss"] < train[0]["loss"]  # the loss falls
    assert sum(r["kind"] == "eval" for r in rows) == 10  # evaluated each epoch
    for f in ("config.json", "best.json", "best.safetensors", "last.json", "last.safetensors", "curves.png"):
        assert (run / f).is_file(), f

    code, out, err = train_cli("eval", "--run", run, "--split", "test")
    assert code == 0, err
    metrics = json.loads((run / "eval-test.json").read_text())
    assert metrics["samples"] == 6 and {"acc", "balanced_acc", "auc", "latent_fd", "latent_cd"} <= set(metrics)
    assert "balanced_acc" in out

    code, out, err = train_cli("predict", "--run", run, "--split", "test")
    assert code == 0, err
    table = pq.read_table(run / "predictions-test.parquet").to_pydict()
    assert len(table["sample_id"]) == 6 and all(0 <= p <= 1 for p in table["prob"])

    code, out, err = train_cli("rollout", "--run", run, "--split", "test", "--horizons", "4,8,16")
    assert code == 0, err
    roll = json.loads((run / "rollout-test.json").read_text())
    assert "latent_fd" in roll["horizons"]["8"] and "skipped" in roll["horizons"]["16"]

    base = tmp_path / "runs" / "none"
    assert train_cli("fit", "--store", sim_store, "--epochs", "1", "--conditioning", "none", "--out", base, "--no-progress")[0] == 0
    assert train_cli("eval", "--run", base)[0] == 0
    code, out, err = train_cli("tabulate", str(run), str(base), "--out", tmp_path / "table.md")
    assert code == 0, err
    assert "| film | jepa | film |" in out and "| none | jepa | none |" in out
    assert "| guidance gain |" in out and " auc |" in out.splitlines()[2] and out.splitlines()[3].endswith("| - |")
    assert (tmp_path / "table.md").read_text().startswith("| run |")


def test_user_errors_are_one_line(sim_store, tmp_path, train_cli):
    code, _, err = train_cli("fit", "--store", sim_store, "--task", "trajectory", "--out", tmp_path / "r", "--no-progress")
    assert code == 2 and "targets/trajectory" in err and len(err.strip().splitlines()) == 1
    code, _, err = train_cli("fit", "--store", tmp_path / "missing.zarr", "--out", tmp_path / "r")
    assert code == 2 and "not a thinkjepa store" in err
    code, _, err = train_cli("eval", "--run", tmp_path / "nothing")
    assert code == 2 and "no checkpoint" in err
    code, _, err = train_cli("fit", "--store", sim_store, "--layers", "3", "--out", tmp_path / "r")
    assert code == 2 and "not in the store" in err


def test_fit_never_writes_into_a_folder_of_the_users(sim_store, tmp_path, train_cli):
    """A non-empty --out that is not a run (here: the user's own config.json) is refused, untouched."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text('{"lr": 0.1}\n')
    code, _, err = train_cli("fit", "--store", sim_store, "--out", mine, "--epochs", "1", "--no-progress")
    assert code == 2 and "not a thinkjepa run; nothing was written" in err and len(err.strip().splitlines()) == 1, err
    assert [p.name for p in mine.iterdir()] == ["config.json"] and (mine / "config.json").read_text() == '{"lr": 0.1}\n'


def test_default_run_folder_chains_from_the_build(sim_store, tmp_path):
    """`thinkjepa-train fit --store cache.zarr` as the README writes it: default run folder, console script."""
    import shutil

    shutil.copytree(sim_store, tmp_path / "cache.zarr")
    proc = subprocess.run([sys.executable, "-m", "thinkjepa_train", "fit", "--epochs", "1", "--no-progress"],
                          cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "runs" / "contact-film" / "best.json").is_file()


@pytest.mark.slow
def test_held_out_contact_accuracy_above_chance_on_a_larger_simulation(tmp_path):
    """192 simulated trials, tiny random-weight encoders: the contact readout generalises above chance."""
    root, store, run = tmp_path / "sim", tmp_path / "cache.zarr", tmp_path / "run"
    py = [sys.executable, "-m"]
    subprocess.run(py + ["thinkjepa_cache", "simulate", "--out", str(root), "--per-scenario", "32", "--seed", "1",
                         "--no-progress"], check=True, capture_output=True)
    subprocess.run(py + ["thinkjepa_cache", "build", "--dataset", "physion-sim", "--root", str(root), "--store", str(store),
                         "--no-progress"], check=True, capture_output=True)
    subprocess.run(py + ["thinkjepa_train", "fit", "--store", str(store), "--epochs", "15", "--out", str(run),
                         "--no-progress"], check=True, capture_output=True)
    subprocess.run(py + ["thinkjepa_train", "eval", "--run", str(run), "--split", "test"], check=True, capture_output=True)
    m = json.loads((run / "eval-test.json").read_text())
    assert m["samples"] == 48
    assert m["balanced_acc"] > 0.55 and m["auc"] > 0.6, m


def test_trajectory_run_writes_plots_predictions_and_a_table(tmp_path, train_cli):
    from thinkjepa_train.data.synthetic import write_synthetic_store

    store = write_synthetic_store(tmp_path / "traj.zarr", task="trajectory")
    run = tmp_path / "runs" / "traj"
    small = ["--dim", "32", "--depth", "2", "--heads", "2", "--epochs", "2", "--no-progress"]
    assert train_cli("fit", "--store", store, "--out", run, *small)[0] == 0
    code, out, err = train_cli("eval", "--run", run)
    assert code == 0, err
    m = json.loads((run / "eval-test.json").read_text())
    assert m["task"] == "trajectory" and {"ade", "fde", "acc"} <= set(m)
    assert (run / "trajectories-test.png").is_file()
    assert train_cli("predict", "--run", run)[0] == 0
    t = pq.read_table(run / "predictions-test.parquet")
    assert t.schema.metadata[b"trajectory_shape"] == b"4,4,3" and len(t["trajectory"][0]) == 4 * 4 * 3
    base = tmp_path / "runs" / "persist"
    assert train_cli("fit", "--store", store, "--model", "persistence", "--out", base, *small)[0] == 0
    assert train_cli("eval", "--run", base)[0] == 0
    code, out, _ = train_cli("tabulate", str(run), str(base))
    assert "| ade | fde | acc |" in out and "| persist | persistence |" in out


def test_eval_by_a_column_reports_every_group_and_their_mean(tmp_path, capsys, sim_store):
    import numpy as np

    from thinkjepa_train.cli import main
    from thinkjepa_train.data.synthetic import write_synthetic_store
    from thinkjepa_train.config.settings import TrainConfig
    from thinkjepa_train.data.samples import StoreData

    store = write_synthetic_store(tmp_path / "s.zarr", n=48)
    run = tmp_path / "run"
    code, _, err = run_main(main, ["fit", "--store", store, "--out", run, "--epochs", "1", "--dim", "32", "--depth", "2",
                                   "--heads", "2", "--no-progress"], capsys)
    assert code == 0, err
    code, out, err = run_main(main, ["eval", "--run", run, "--split", "test", "--by", "group"], capsys)
    assert code == 0, err
    res = json.loads((run / "eval-test.json").read_text())
    by = res["by"]
    assert set(by["groups"]) == {"g0", "g1", "g2"} and sum(g["samples"] for g in by["groups"].values()) == res["samples"]
    assert by["mean"]["acc"] == pytest.approx(np.mean([g["acc"] for g in by["groups"].values()]))
    assert "mean over groups" in out
    # each group's accuracy, recomputed by hand from the predictions
    code, _, err = run_main(main, ["predict", "--run", run, "--split", "test", "--out", tmp_path / "p.parquet"], capsys)
    p = pq.read_table(tmp_path / "p.parquet").to_pydict()
    group = StoreData(TrainConfig(store=str(store))).column("group")
    for g, m in by["groups"].items():
        hits = [(prob > 0.5) == bool(lab) for prob, lab, i in zip(p["prob"], p["label"], p["index"]) if group[i] == g]
        assert m["acc"] == pytest.approx(np.mean(hits))
    code, out, _ = run_main(main, ["tabulate", run], capsys)
    assert code == 0 and f"| {run.name}: group g1 |" in out and f"| {run.name}: mean over groups |" in out
    code, _, err = run_main(main, ["eval", "--run", run, "--by", "colour"], capsys)
    assert code == 2 and "no per-sample column 'colour' (it has split, group, label)" in err
    # Physion's group is its scenario: --by scenario on a built store
    sim = StoreData(TrainConfig(store=str(sim_store)))
    assert set(sim.column("scenario")) <= {"collide", "roll", "drop", "dominoes", "support", "contain"}
