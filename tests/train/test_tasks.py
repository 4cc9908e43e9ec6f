"""A task of one's own, from this file alone: a new target array and head, trained, evaluated, predicted
and tabulated through the real CLI, in-process and as an installed `thinkjepa.tasks` plug-in."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from torch import nn

from conftest import REPO, TESTS, run_main
from thinkjepa_cache.store import Store, TargetSpec
from thinkjepa_train.data.synthetic import write_synthetic_store
from thinkjepa_train.tasks import Accumulator, Task, get_task, register, reported_metrics

pytestmark = pytest.mark.integration

FAST = ["--dim", "32", "--depth", "2", "--heads", "2", "--log-every", "1000", "--no-progress"]


class MeanAbsError(Accumulator):
    def add(self, batch: dict, out: dict) -> None:
        self.hold(score_hat=out["score"], score=batch["score"])  # [B, 2] each

    def result(self) -> dict[str, float]:
        a = self.arrays()
        return {"mae": float(np.abs(a["score_hat"] - a["score"]).mean())}


class ScoreHead(nn.Module):
    """A linear readout of the mean latent over steps and patches."""

    def __init__(self, dim: int, out: int):
        super().__init__()
        self.out = nn.Linear(dim, out)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:  # [B, T, P, D] -> [B, out]
        return self.out(latents.mean((1, 2)))


class Score(Task):
    """Two numbers per sample (targets/score), regressed from the latents; the head's width comes from
    the target's shape in the store header."""

    name = "score"
    selection = ("mae", False)
    columns = ("mae",)
    metric_names = ("mae",)
    lower_is_better = ("mae",)

    def small_arrays(self, cfg) -> list[str]:
        return ["targets/score"]

    def layout_fields(self, header):
        return {"task_dims": header.dims.targets["score"].shape}  # (2,)

    def item(self, ds, i, w):
        return {"score": torch.tensor(ds.data.task_data["targets/score"][i], dtype=torch.float32)}

    def head(self, cfg, layout, predicts):
        return ScoreHead(layout.dim, layout.task_dims[0])

    def outputs(self, model, batch, past, future_hat):
        return {"score": model.head(past)}  # the observed steps

    def loss(self, out, batch, cfg, evaluating):
        return torch.nn.functional.mse_loss(out["score"].float(), batch["score"])

    def metrics(self, keep: bool) -> Accumulator:
        return MeanAbsError(keep)

    def prediction_columns(self, arrays):
        return {"score_hat": arrays["score_hat"].tolist(), "score": arrays["score"].tolist()}, {}


register(Score())


def score_store(path: Path, tmp: Path) -> tuple[str, np.ndarray]:
    """A synthetic store's arrays plus targets/score, a linear function of each sample's observed latents
    (so the head can learn it from what the model sees), written through the store API."""
    src = Store.open(write_synthetic_store(tmp / "src.zarr", n=64, seed=3))
    past = src.read("vjepa/past", slice(None))  # [N, tp, P, D]
    score = np.stack([past[..., :4].mean((1, 2, 3)) * 4.0, past[..., 4:8].mean((1, 2, 3)) * -4.0], 1)  # [N, 2]
    score = score.astype(np.float32)
    dims = src.header.dims
    dims = dataclasses.replace(dims, targets={**dims.targets, "score": TargetSpec((2,), "float32", ("score_dim",))})
    header = dataclasses.replace(src.header, task="score", dims=dims)
    samples = {c: src.strings(c).tolist() for c in ("sample_id", "split", "source")}
    dst = Store.create(str(path), header, 3, samples=samples)
    for sh in range(dst.num_shards):
        lo, hi = dst.shard_range(sh)
        rows = {sp.name: np.asarray(src.zarr_array(sp.name)[lo:hi]) for sp in header.schema()
                if sp.name not in ("done", "failed", "targets/score")}
        dst.write_shard(sh, {**rows, "targets/score": score[lo:hi]}, np.ones(hi - lo, bool), np.zeros(hi - lo, bool),
                        [""] * (hi - lo))
    return str(path), score


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("score")
    return score_store(tmp / "score.zarr", tmp)


def test_a_task_registered_here_trains_evaluates_predicts_and_tabulates(scored, tmp_path, capsys):
    from thinkjepa_train.cli import main

    store, score = scored
    assert get_task("score").name == "score" and "mae" in reported_metrics()
    run = tmp_path / "run"
    code, out, err = run_main(main, ["fit", "--store", store, "--out", run, "--epochs", "30", "--head-lr", "3e-2", *FAST], capsys)
    assert code == 0, err
    assert "task score" in out  # the store's own task, found in the registry
    assert json.loads((run / "config.json").read_text())["task"] == "score"
    assert json.loads((run / "config.json").read_text())["layout"]["task_dims"] == [2]  # from the header's target shape
    code, out, err = run_main(main, ["eval", "--run", run, "--split", "test"], capsys)
    assert code == 0, err
    ev = json.loads((run / "eval-test.json").read_text())
    assert ev["task"] == "score" and {"mae", "latent_fd", "loss"} <= set(ev)
    test = Store.open(store).strings("split") == "test"
    trivial = float(np.abs(score[test] - score[~test].mean(0)).mean())  # predicting the mean of the other splits
    assert ev["mae"] < 0.5 * trivial, (ev["mae"], trivial)  # the head learned the target through the task's loss
    code, out, err = run_main(main, ["predict", "--run", run, "--split", "test"], capsys)
    assert code == 0, err
    pred = pq.read_table(run / "predictions-test.parquet").to_pydict()
    assert set(pred) == {"sample_id", "index", "score_hat", "score"} and len(pred["score"]) == int(test.sum())
    np.testing.assert_allclose(pred["score"], score[pred["index"]], rtol=1e-6)
    assert np.asarray(pred["score_hat"]).shape == (int(test.sum()), 2)
    code, out, err = run_main(main, ["tabulate", str(run), "--split", "test"], capsys)
    assert code == 0 and "| mae |" in out.splitlines()[0] + "|"


def test_a_task_plug_in_is_found_through_its_entry_point(scored, tmp_path):
    """An installed distribution that names a module under `thinkjepa.tasks`: the console script imports
    it, so `fit --task score` works without any project file knowing the task."""
    site = tmp_path / "site"
    dist = site / "score_task-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: score-task\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[thinkjepa.tasks]\nscore = score_task\n")
    (site / "score_task.py").write_text(f"import sys\nsys.path[:0] = [{str(TESTS / 'train')!r}, {str(TESTS)!r}]\n"
                                        "import test_tasks  # noqa: F401  (registers Score on import)\n")
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "PYTHONPATH": str(site)}
    cmd = [str(bin_dir / "thinkjepa-train"), "fit", "--store", scored[0], "--task", "score", "--out", str(tmp_path / "run"),
           "--epochs", "1", *FAST]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "run" / "config.json").read_text())["task"] == "score"
    r = subprocess.run(cmd[:4] + ["--task", "scor", "--out", str(tmp_path / "typo")], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 2 and "--task must be one of contact, trajectory, rollout, score, got 'scor'" in r.stderr


def test_a_task_name_is_taken_once():
    class Other(Task):
        name = "score"

    with pytest.raises(ValueError, match="already registered"):
        register(Other())
    from thinkjepa_cache.infra.errors import UserError

    with pytest.raises(UserError, match="unknown task 'nope'.*docs/tasks.md"):
        get_task("nope")


def test_a_tasks_errors_are_lower_is_better_in_grid_tables():
    from thinkjepa_train.experiments.grid import lower_is_better

    assert lower_is_better("mae") and lower_is_better("latent_fd") and not lower_is_better("auc")  # Score declares mae
    assert lower_is_better("A@8") and not lower_is_better("Acc@8")  # the trajectory task's per-horizon metrics


def test_no_task_is_known_by_name_outside_the_task_modules():
    """What makes a task one file: nothing else in stage two branches on a task's name."""
    import re

    root = REPO / "thinkjepa_train"
    branch = re.compile(r"task\s*(==|!=)|[\"'](contact|trajectory|rollout)[\"']\s*(==|!=|in\b)|(==|!=)\s*[\"'](contact|trajectory|rollout)[\"']")
    hits = [f"{p.relative_to(root)}:{k}: {line.strip()}" for p in root.rglob("*.py") if "tasks" not in p.parts
            for k, line in enumerate(p.read_text().splitlines(), 1) if branch.search(line)]
    assert not hits, hits
