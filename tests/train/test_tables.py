"""The run tables (tabulate, grid table) with undefined metrics: an AUC on a one-class split is null in
the JSON (NaN), and so is a guidance gain made from it; both print as "no value", never fail."""

from __future__ import annotations

import json

import pytest

from thinkjepa_train.cli.tabulate import table
from thinkjepa_train.experiments.grid_table import collect, markdown

pytestmark = pytest.mark.unit


def test_tabulate_prints_a_null_auc_and_gain_as_no_value(tmp_path):
    run = tmp_path / "one-class"
    run.mkdir()
    (run / "eval-test.json").write_text(json.dumps({
        "task": "contact", "model": "jepa", "conditioning": "film", "acc": 1.0, "balanced_acc": 0.5, "auc": None,
        "guidance_gain": {"metric": "auc", "own": None, "permuted": None, "gain": None}}))
    text = table([run], "test")
    assert "| one-class | jepa | film | 1.000 | 0.500 | - | - |" in text, text


def test_grid_table_leaves_null_metrics_out_of_the_mean(tmp_path):
    grid = {"title": "t", "paper_table": "", "split": "test", "seeds": [0, 1], "metrics": ["acc", "auc", "gain"],
            "rows": [{"name": "film", "label": "FiLM", "paper": {}}]}
    (tmp_path / "grid.json").write_text(json.dumps({"grid": grid}))
    for seed, auc in ((0, None), (1, 0.75)):
        cell = tmp_path / "runs" / "film" / f"seed{seed}"
        cell.mkdir(parents=True)
        (cell / "result.json").write_text(json.dumps({"metrics": {"acc": 0.5, "auc": auc, "gain": None}}))
    g, rows = collect(tmp_path)
    assert rows[0]["values"] == {"acc": [0.5, 0.5], "auc": [0.75], "gain": []}
    text = markdown(g, rows)
    assert "| FiLM | **0.5000 ± 0.0000** |  | **0.7500** |  | — |  | 2/2 |" in text, text


def test_the_planning_table_counts_the_episodes_a_planner_ended_nearer_than_random():
    """benchmarks/planning_table.py's paired column: per seed, not by the means (which a far failure skews)."""
    import importlib.util

    from conftest import REPO

    spec = importlib.util.spec_from_file_location("planning_table", REPO / "benchmarks" / "planning_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    def res(*finals):
        eps = [{"seed": 100 + k, "final_distance": d, "success": d < 0.05, "true": [0.2, d], "steps": 3}
               for k, d in enumerate(finals)]
        mean = {"mean": None, "std": None}
        return {"episodes": eps, "summary": {"final_distance": {"mean": sum(finals) / len(finals), "std": 0.0},
                                             "steps": {"mean": 3.0, "std": 0.0}, "latent_true_r": None,
                                             "prediction_error": mean, "persistence_error": mean, "prediction_fd": mean,
                                             "persistence_fd": mean, "seconds_per_step": {"encode": 0, "search": 0, "env": 0}}}

    random = res(0.10, 0.20, 0.30)
    learned = res(0.02, 0.25, 0.90)  # a mean above random's (0.39 against 0.20), nearer in 1 of the 3 episodes
    assert mod.nearer(learned, random) == "1/3" and mod.nearer(random, random) == ""
    assert "| learned | 1/3 | 0.200 | 0.390 ± 0.000 | 3.0 ± 0.0 | 1/3 |" in mod.row_line("learned", learned, random)
