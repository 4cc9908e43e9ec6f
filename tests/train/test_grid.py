"""Experiment grids: validation before any run, resume after SIGKILL with every cell finished exactly once,
failures recorded while the other cells finish, and the dask engine giving the sequential metrics."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from conftest import REPO, run_main
from thinkjepa_train.data.synthetic import write_synthetic_store
from thinkjepa_train.experiments.grid import load_grid, run_grid

pytestmark = pytest.mark.integration

GRID = """
[grid]
title = "test grid"
paper_table = "tab:test"
seeds = [0, 1]
split = "test"
metrics = ["acc", "auc", "gain"]

[base]
epochs = 2
dim = 32
depth = 1
heads = 2
batch_size = 8
log_every = 1000
checkpoint_every = 2

[rows.none]
label = "no guidance"
conditioning = "none"
paper = { acc = 0.5 }

[rows.film]
label = "FiLM"
paper = { acc = 0.9, auc = 0.95 }

[rows.adaln]
label = "adaLN"
conditioning = "adaln"
"""


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("grid") / "syn.zarr", n=48)


@pytest.fixture(scope="module")
def grid_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("gridfile") / "g.toml"
    path.write_text(GRID)
    return path


@pytest.fixture(scope="module")
def reference(grid_file, store, tmp_path_factory):
    """The grid run sequentially, uninterrupted, in this process."""
    out = tmp_path_factory.mktemp("ref") / "out"
    states = run_grid(load_grid(grid_file), store, out, echo=lambda *a: None)
    assert set(states.values()) == {"finished"}
    return out


def results(out: Path) -> dict:
    return {(p.parent.parent.name, p.parent.name): json.loads(p.read_text())["metrics"]
            for p in sorted((out / "runs").glob("*/*/result.json"))}


def events(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "grid.jsonl").read_text().splitlines()]


def train_cli(*args):
    return subprocess.run([sys.executable, "-m", "thinkjepa_train", *map(str, args)], capture_output=True, text=True,
                          env=os.environ.copy())


def test_sigkill_mid_row_then_rerun_finishes_every_cell_once_with_the_uninterrupted_metrics(grid_file, store, reference,
                                                                                             tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "thinkjepa_train", "grid", "run", str(grid_file), "--store", store, "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=os.environ.copy())
    deadline, killed = time.time() + 180, False
    while time.time() < deadline and proc.poll() is None:
        if (out / "grid.jsonl").exists():
            ev = events(out)
            finished = sum(e["event"] == "finish" for e in ev)
            started = ev[-1]["event"] == "start"
            running = ev[-1] if started else None
            if finished >= 2 and running and (cell := out / "runs" / running["row"] / f"seed{running['seed']}" / "last.json").exists():
                os.kill(proc.pid, signal.SIGKILL)  # mid-row: the running cell has a checkpoint, no result
                killed = True
                break
        time.sleep(0.01)
    proc.wait()
    assert killed, "the grid finished before it could be killed"
    before = set(results(out))
    assert len(before) >= 2 and not (cell.parent / "result.json").exists()
    first_run = len(events(out))
    res = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    assert res.returncode == 0, res.stderr
    assert f"{6 - len(before)} cells to run ({len(before)} finished)" in res.stdout
    ev = events(out)
    finishes = Counter((e["row"], f"seed{e['seed']}") for e in ev if e["event"] == "finish")
    assert len(finishes) == 6 and set(finishes.values()) == {1}  # every cell finished exactly once
    rerun = {(e["row"], f"seed{e['seed']}") for e in ev[first_run:] if e["event"] == "start"}
    assert rerun == set(finishes) - before  # finished cells were skipped; the killed one was resumed
    a, b = results(out), results(reference)
    assert a.keys() == b.keys()
    for cell in a:  # the resumed cell and the rest: the uninterrupted metrics (bit for bit in isolation; the
        for m in a[cell]:  # in-process reference may run after tests that change torch's thread count)
            assert a[cell][m] == pytest.approx(b[cell][m], rel=1e-6, abs=1e-9), (cell, m)


def test_a_bad_row_stops_the_grid_before_anything_runs(store, tmp_path):
    from conftest import run_captured
    from thinkjepa_train.cli import main

    def grid_run(g, store):
        return run_captured(main, ["grid", "run", g, "--store", store, "--out", tmp_path / "bad"])

    for bad, msg in (('conditioning = "films"', "row 'film': --conditioning must be one of"),
                     ("colour = 3", "bad.toml: unknown key 'rows.film.colour'"),
                     ("lr = 'fast'", "bad.toml: 'rows.film.lr' must be float, got 'fast'"),
                     ("seed = 4", "bad.toml: 'rows.film.seed' may not be set here"),
                     ('[rows."a/b"]', "row 'a/b': a row name is a folder name")):
        g = tmp_path / "bad.toml"
        g.write_text(GRID.replace('label = "FiLM"', f'label = "FiLM"\n{bad}'))
        code, _, err = grid_run(g, store)
        assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "bad").exists()  # nothing ran, nothing was written
    g.write_text(GRID)  # a good grid on a store that is not there
    code, _, err = grid_run(g, tmp_path / "nothing.zarr")
    assert code == 2 and "not a thinkjepa store" in err and not (tmp_path / "bad").exists()
    g.write_text(GRID.replace('metrics = ["acc", "auc", "gain"]', 'metrics = ["acc", "accuracy"]'))
    code, _, err = grid_run(g, store)
    assert code == 2 and "metric 'accuracy' is not one evaluation reports" in err


def test_a_row_failing_at_run_time_is_recorded_and_the_others_finish(store, tmp_path, capsys):
    from thinkjepa_train.cli import main

    g = tmp_path / "g.toml"
    g.write_text(GRID.replace('conditioning = "adaln"', 'conditioning = "adaln"\nlayers = "0,99"'))  # 99: not in the store
    out = tmp_path / "out"
    code, stdout, _ = run_main(main, ["grid", "run", str(g), "--store", store, "--out", str(out)], capsys)
    assert code == 1 and "failed: adaln seed 0, adaln seed 1" in stdout
    assert set(results(out)) == {(r, f"seed{s}") for r in ("none", "film") for s in (0, 1)}
    failed = json.loads((out / "runs" / "adaln" / "seed0" / "failed.json").read_text())
    assert "layers [99] are not in the store" in failed["error"]
    code, table, _ = run_main(main, ["grid", "table", str(out)], capsys)
    assert code == 0
    adaln = next(line for line in table.splitlines() if line.startswith("| adaLN"))
    assert "failed: seed 0:" in adaln and "layers [99]" in adaln and "0/2" in adaln
    film = next(line for line in table.splitlines() if line.startswith("| FiLM"))
    assert " ± " in film and "0.900" in film and "2/2" in film  # ours over two seeds, the paper's number beside
    assert (out / "table.csv").read_text().count("\n") == 4 and (out / "table.png").stat().st_size > 1000
    none = next(line for line in table.splitlines() if line.startswith("| no guidance"))
    assert none.count("—") == 1  # no guidance gain for the unguided row
    g.write_text(g.read_text().replace("epochs = 2", "epochs = 4"))  # edited after cells finished
    code, _, err = run_main(main, ["grid", "run", str(g), "--store", store, "--out", str(out)], capsys)
    assert code == 2 and "row 'none' seed 0 finished with epochs = 2, the grid now says 4" in err


def test_the_table_marks_the_best_value_per_column_and_runs_while_cells_are_pending(reference, tmp_path, capsys):
    import shutil

    from thinkjepa_train.cli import main
    from thinkjepa_train.experiments.grid_table import best_per_metric, collect

    partial = tmp_path / "partial"
    shutil.copytree(reference, partial)
    (partial / "runs" / "adaln" / "seed1" / "result.json").unlink()  # as if still running
    code, table, _ = run_main(main, ["grid", "table", str(partial)], capsys)
    assert code == 0 and "1 pending" in table
    grid, rows = collect(partial)
    best = best_per_metric(grid, rows)
    for m, name in best.items():
        means = {r["name"]: sum(r["values"][m]) / len(r["values"][m]) for r in rows if r["values"][m]}
        assert means[name] == max(means.values())  # acc, auc, gain: higher is better
        line = next(line for line in table.splitlines() if line.startswith(f"| {next(r['label'] for r in rows if r['name'] == name)}"))
        assert "**" in line


def test_two_dask_workers_give_the_sequential_metrics(store, reference, tmp_path):
    """Seed 0's three cells (one per row) on a local cluster of two workers: the sequential run's metrics."""
    grid = tmp_path / "g.toml"
    grid.write_text(GRID.replace("seeds = [0, 1]", "seeds = [0]"))
    out = tmp_path / "dask"
    states = run_grid(load_grid(grid), str(store), out, workers=2, echo=lambda *a: None)
    assert set(states.values()) == {"finished"}
    a, b = results(out), results(reference)
    assert set(a) == {cell for cell in b if cell[1] == "seed0"} and len(a) == 3
    for cell in a:  # one torch thread per dask worker against two in this process: float summation order differs
        for m in a[cell]:
            assert a[cell][m] == pytest.approx(b[cell][m], abs=1e-4), (cell, m)


def test_shipped_grids_validate_and_name_the_paper_table():
    from thinkjepa_cache.datasets import available_datasets

    files = sorted((REPO / "pipelines" / "grids").glob("*.toml"))
    assert len(files) >= 9
    for f in files:
        g = load_grid(f)
        assert g.rows and (g.paper_table or g.dataset == "physion-sim" or g.plan), f
        if g.paper_table:
            assert any(r.paper for r in g.rows), f  # the paper's numbers kept beside the rows
    for name in available_datasets():  # the dataset folder holds pipelines only
        assert "[dataset]" in (REPO / "pipelines" / f"{name}.toml").read_text()


def test_a_worker_killed_each_time_it_runs_a_cell_fails_that_cell_and_every_other_cell_runs_exactly_once(store, tmp_path):
    """A real local dask cluster; every worker process that starts the doomed cell gets SIGKILL. Dask gives
    up on it (KilledWorker) and the grid records it as failed, the other cells finish; a rerun finishes it
    and runs no finished cell again."""
    import threading

    import dask
    import distributed  # noqa: F401  (its config defaults must be loaded before dask.config.set adds to them)

    path = tmp_path / "g.toml"
    path.write_text(GRID.replace("seeds = [0, 1]", "seeds = [0]").split("[rows.adaln]")[0])
    grid = load_grid(path)
    out = tmp_path / "out"
    stop, killed = threading.Event(), []

    def killer():
        while not stop.is_set():
            try:
                for ev in events(out):
                    if ev["event"] == "start" and ev["row"] == "film" and ev["pid"] not in killed:
                        killed.append(ev["pid"])
                        os.kill(ev["pid"], signal.SIGKILL)
            except (FileNotFoundError, ValueError, ProcessLookupError):  # no log yet, a line being written
                pass
            time.sleep(0.05)

    thread = threading.Thread(target=killer)
    thread.start()
    try:
        with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
            states = run_grid(grid, str(store), out, workers=2, echo=lambda *a: None)
    finally:
        stop.set()
        thread.join()
    assert len(killed) == 2 and states == {("none", 0): "finished", ("film", 0): "failed"}
    failure = json.loads((out / "runs" / "film" / "seed0" / "failed.json").read_text())
    assert "died each time it ran it" in failure["error"] and "KilledWorker" in failure["error"]
    states = run_grid(grid, str(store), out, workers=2, echo=lambda *a: None)
    assert set(states.values()) == {"finished"}
    starts = Counter(e["row"] for e in events(out) if e["event"] == "start")
    assert starts == {"none": 1, "film": 3}  # two killed tries and the rerun's; none never again


def test_a_finished_cell_run_again_returns_its_record_and_does_no_work(reference, grid_file, store):
    """What dask does when the worker holding a finished cell's result dies: it runs the task again."""
    from thinkjepa_train.experiments.grid import run_cell

    grid = load_grid(grid_file)
    result = reference / "runs" / "film" / "seed0" / "result.json"
    before = (result.stat().st_mtime_ns, len(events(reference)))
    rec = run_cell(grid, grid.rows[1], 0, str(store), str(reference), "cpu")
    assert rec == json.loads(result.read_text())
    new = events(reference)[before[1]:]
    assert result.stat().st_mtime_ns == before[0] and [e["event"] for e in new] == ["skip"]


def test_a_grid_by_a_column_tables_every_metric_per_group(store, tmp_path):
    from thinkjepa_train.experiments.grid_table import write_table

    text = GRID.split("[rows.none]")[0].replace('metrics = ["acc", "auc", "gain"]', 'metrics = ["acc", "auc", "gain"]\nby = "group"')
    text = text.replace("epochs = 2", "epochs = 1") + '[rows.film]\nlabel = "FiLM"\n'
    (tmp_path / "g.toml").write_text(text)
    out = tmp_path / "out"
    states = run_grid(load_grid(tmp_path / "g.toml"), store, out, echo=lambda *a: None)
    assert set(states.values()) == {"finished"}
    recs = [json.loads((out / "runs" / "film" / f"seed{s}" / "result.json").read_text()) for s in (0, 1)]
    assert set(recs[0]["by"]["groups"]) == {"g0", "g1", "g2"}
    md = write_table(out)
    assert "**acc per group**" in md and "**auc per group**" in md and "gain per group" not in md
    row = next(line for line in md.split("**acc per group**")[1].splitlines() if line.startswith("| FiLM"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    import numpy as np

    for g, c in zip(["g0", "g1", "g2"], cells[1:4]):
        vals = [r["by"]["groups"][g]["acc"] for r in recs]
        assert c.startswith(f"{np.mean(vals):.4f} ± "), (g, c, vals)
    (tmp_path / "bad.toml").write_text(text.replace('by = "group"', 'by = "colour"'))
    with pytest.raises(Exception, match="no per-sample column 'colour'"):
        run_grid(load_grid(tmp_path / "bad.toml"), store, tmp_path / "bad", echo=lambda *a: None)
    assert not (tmp_path / "bad").exists()
