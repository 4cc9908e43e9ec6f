"""What a rollout run learned about its actions, through a store, `fit` and `eval`/`rollout`: on a store
whose every latent step is the last one plus a known function of the actions (data/synthetic.py's rollout
dynamics), a predictor that predicts the change learns it (its error below persistence's) and uses its
actions (fed another sample's actions, its error rises); both are printed and recorded by eval and rollout
(evaluation.action_diagnostics). The fast form of the mechanism is tests/train/test_dynamics.py."""

from __future__ import annotations

import json

import pytest

from conftest import run_main
from thinkjepa_train.data.synthetic import write_synthetic_store

pytestmark = pytest.mark.integration
SMALL = ["--dim", "32", "--depth", "2", "--heads", "2", "--conditioning", "none", "--batch-size", "8", "--no-progress"]


@pytest.fixture(scope="module")
def action_store(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("act") / "roll.zarr", n=96, task="rollout")


def test_eval_and_rollout_show_the_model_beats_persistence_and_uses_its_actions(action_store, tmp_path, capsys):
    from thinkjepa_train.cli import main

    run = tmp_path / "run"
    code, _, err = run_main(main, ["fit", "--store", action_store, "--out", str(run), "--epochs", "12", "--lr", "2e-3",
                                   "--predict-change", *SMALL], capsys)
    assert code == 0, err
    code, out, err = run_main(main, ["eval", "--run", str(run)], capsys)
    assert code == 0, err
    d = json.loads((run / "eval-test.json").read_text())["actions"]
    assert "model/persistence" in out and "permuted/own" in out
    assert d["vs_persistence"] < 0.8, d["vs_persistence"]
    assert d["permuted_vs_own"] > 1.3, d["permuted_vs_own"]
    assert len(d["model"]["fd_per_step"]) == len(d["persistence"]["fd_per_step"]) == 2  # every stored future step
    code, out, err = run_main(main, ["rollout", "--run", str(run), "--horizons", "2,4"], capsys)
    assert code == 0, err
    assert json.loads((run / "rollout-test.json").read_text())["actions"] == d  # the same diagnostics, one definition
    assert "permuted actions" in out


def test_fit_standardises_actions_with_the_train_splits_statistics(action_store, tmp_path, capsys):
    """fit --standardise-actions: the checkpoint holds the train split's action mean and std, per latent
    step's action as the predictor reads it."""
    import numpy as np

    from thinkjepa_cache.store import Store
    from thinkjepa_train.api import load_run
    from thinkjepa_train.cli import main

    run = tmp_path / "run"
    code, _, err = run_main(main, ["fit", "--store", action_store, "--out", str(run), "--epochs", "1",
                                   "--standardise-actions", *SMALL], capsys)
    assert code == 0, err
    loaded = load_run(run)
    idx = loaded.data.indices("train")
    rows = Store.open(action_store).read("targets/actions", slice(None))[idx]  # [N, frames, A]
    per_step = rows.reshape(-1, loaded.data.layout.action_dim)
    assert np.allclose(loaded.model.predictor.action_mean.numpy(), per_step.mean(0), atol=1e-5)
    assert np.allclose(loaded.model.predictor.action_std.numpy(), per_step.std(0, ddof=1), atol=1e-4)
