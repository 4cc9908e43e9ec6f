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
