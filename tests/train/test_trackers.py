"""Trackers, offline against the real libraries: what each logged is read back with that library's own
reader (TensorBoard's event accumulator, MLflow's client on a local file store, the records of a W&B
offline run folder) and equals metrics.jsonl; `fit --resume` and `eval` write into the same tracker run."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from thinkjepa_train.cli import main as train_main
from thinkjepa_train.data.synthetic import write_synthetic_store
from thinkjepa_train.training.tracking import Tracker, Trackers, flatten

from conftest import run_main
from trainutil import two_row_grid

pytestmark = [pytest.mark.integration, pytest.mark.lowest]  # version-sensitive APIs: CI runs these on the oldest versions too


def train_cli(capsys, *args):
    return run_main(train_main, [str(a) for a in args], capsys)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("trk") / "syn.zarr", n=32)


def fit_resume_eval(capsys, store, run: Path, tracker: str) -> list[dict]:
    """Two epochs, then --resume to four (no --tracker: the run's own continues), then eval."""
    common = ["--store", store, "--out", run, "--dim", 32, "--depth", 1, "--heads", 2, "--batch-size", 8, "--log-every", 1,
              "--no-progress"]
    code, _, err = train_cli(capsys, "fit", *common, "--epochs", 2, "--tracker", tracker)
    assert code == 0, err
    first = json.loads((run / "trackers.json").read_text())
    code, _, err = train_cli(capsys, "fit", *common, "--epochs", 4, "--resume")
    assert code == 0, err
    assert json.loads((run / "trackers.json").read_text()) == first  # the same tracker run, not a new one
    code, _, err = train_cli(capsys, "eval", "--run", run, "--split", "test")
    assert code == 0, err
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def expected(rows: list[dict], key: str) -> dict[int, float]:
    """{step: value} of one tracker key, from metrics.jsonl."""
    out = {}
    for r in rows:
        v = flatten(r).get(key)
        if v is not None:
            out[r["step"]] = v
    return out


def test_tensorboard_events_equal_the_log_and_resume_continues_them(store, tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    rows = fit_resume_eval(capsys, store, run, "tensorboard")
    acc = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    loss = {e.step: e.value for e in acc.Scalars("train/loss")}
    want = expected(rows, "train/loss")
    assert max(want) > 4 and set(loss) == set(want)  # steps from both fits (4 per epoch x 4 epochs)
    assert all(loss[s] == pytest.approx(v, rel=1e-6) for s, v in want.items())
    auc = {e.step: e.value for e in acc.Scalars("val/auc")}
    assert auc == pytest.approx(expected(rows, "val/auc"), rel=1e-6) and len(auc) == 4
    assert "val/guidance/block0/ratio" in acc.Tags()["scalars"]  # the guidance diagnostics
    assert any(t.startswith("eval-test/") for t in acc.Tags()["scalars"])  # eval's results, same run
    assert "plots/curves" in acc.Tags()["images"]
    eval_res = json.loads((run / "eval-test.json").read_text())
    assert acc.Scalars("eval-test/auc")[-1].value == pytest.approx(eval_res["auc"], rel=1e-6)


def test_mlflow_file_store_run_equals_the_log_and_resume_continues_it(store, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", (tmp_path / "mlruns").as_uri())
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # MLflow 3 keeps the file store behind this switch
    from mlflow.tracking import MlflowClient

    run = tmp_path / "run"
    rows = fit_resume_eval(capsys, store, run, "mlflow")
    state = json.loads((run / "trackers.json").read_text())["trackers"]["mlflow"]
    client = MlflowClient(state["tracking_uri"])
    exp = client.get_experiment_by_name("thinkjepa")
    assert [r.info.run_id for r in client.search_runs([exp.experiment_id])] == [state["run_id"]]  # one run
    loss = {m.step: m.value for m in client.get_metric_history(state["run_id"], "train/loss")}
    want = expected(rows, "train/loss")
    assert max(want) > 4 and loss == pytest.approx(want, rel=1e-6)
    eval_res = json.loads((run / "eval-test.json").read_text())
    assert client.get_run(state["run_id"]).data.metrics["eval-test/auc"] == pytest.approx(eval_res["auc"], rel=1e-6)
    assert client.get_run(state["run_id"]).info.status == "FINISHED"
    assert {a.path for a in client.list_artifacts(state["run_id"])} >= {"plots", "eval"}


def wandb_records(path: Path):
    """The protobuf records of a W&B run file: its LevelDB-log framing (32 KiB blocks, 7-byte headers:
    crc32c, length, type full/first/middle/last) after the 7-byte ':W&B' header."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    pos, block, part = 7, 32768, b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if length == 0 and kind == 0:
            pos += left
            continue
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        if kind in (1, 2):
            part = chunk
        else:
            part += chunk
        if kind in (1, 4):
            rec = pb.Record()
            rec.ParseFromString(part)
            yield rec


def test_wandb_offline_run_equals_the_log_and_resume_continues_it(store, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "run"
    rows = fit_resume_eval(capsys, store, run, "wandb")
    run_id = json.loads((run / "trackers.json").read_text())["trackers"]["wandb"]["id"]
    files = sorted((run / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(files) == 3  # fit, the resumed fit, eval: one run id
    loss, ids, evals = {}, set(), {}
    for f in files:
        for rec in wandb_records(f):
            kind = rec.WhichOneof("record_type")
            if kind == "run":
                ids.add(rec.run.run_id)
            elif kind == "history":
                items = {i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in rec.history.item}
                if "train/loss" in items:
                    loss[int(items["_step"])] = items["train/loss"]
                evals.update({k: v for k, v in items.items() if k.startswith("eval-test/")})
    assert ids == {run_id}
    assert evals["eval-test/auc"] == pytest.approx(json.loads((run / "eval-test.json").read_text())["auc"], rel=1e-6)
    want = expected(rows, "train/loss")
    assert max(want) > 4 and loss == pytest.approx(want, rel=1e-6)


def test_a_tracker_that_cannot_start_stops_fit_before_training(store, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "bogus-scheme://nowhere")
    run = tmp_path / "run"
    code, _, err = train_cli(capsys, "fit", "--store", store, "--out", run, "--dim", 32, "--depth", 1, "--heads", 2,
                             "--epochs", 1, "--no-progress", "--tracker", "mlflow")
    assert code == 2 and "--tracker mlflow could not start" in err and "Traceback" not in err
    assert not run.exists()  # the refused start left nothing behind, the run's lease folder included
    import socket
    import time

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there: an unreachable tracking server
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"http://127.0.0.1:{port}")
    start = time.monotonic()
    code, _, err = train_cli(capsys, "fit", "--store", store, "--out", run, "--dim", 32, "--depth", 1, "--heads", 2,
                             "--epochs", 1, "--no-progress", "--tracker", "mlflow")
    assert code == 2 and "--tracker mlflow could not start" in err and time.monotonic() - start < 60, err
    assert not run.exists()
    code, _, err = train_cli(capsys, "fit", "--store", store, "--out", run, "--epochs", 1, "--tracker", "tensorbored")
    assert code == 2 and "known trackers are tensorboard, wandb, mlflow" in err


def test_a_tracker_failing_mid_run_is_dropped_with_one_warning(tmp_path, capsys):
    class Flaky(Tracker):
        name = "flaky"
        calls = 0

        def log(self, values, step):
            Flaky.calls += 1
            raise ConnectionError("server went away")

    t = Trackers(tmp_path, [Flaky(tmp_path, "x", {}, {})])
    t.log_row({"kind": "train", "step": 1, "loss": 0.5})
    t.log_row({"kind": "train", "step": 2, "loss": 0.4})
    err = capsys.readouterr().err
    assert Flaky.calls == 1 and err.count("tracker flaky failed to log (ConnectionError: server went away)") == 1
    assert not t


def test_a_grid_names_each_cells_tracker_run_by_grid_row_and_seed(store, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from thinkjepa_train.experiments.grid import load_grid, run_grid

    text = two_row_grid("tracked", 1, 'trackers = ["tensorboard"]')
    (tmp_path / "tracked.toml").write_text(text)
    out = tmp_path / "out"
    states = run_grid(load_grid(tmp_path / "tracked.toml"), store, out, echo=lambda *a: None)
    assert set(states.values()) == {"finished"}
    for row in ("film", "none"):
        cell = out / "runs" / row / "seed0"
        assert json.loads((cell / "trackers.json").read_text())["label"] == f"tracked/{row}/seed0"
        acc = EventAccumulator(str(cell / "tensorboard"))
        acc.Reload()
        result = json.loads((cell / "result.json").read_text())["metrics"]
        assert acc.Scalars("grid-test/auc")[-1].value == pytest.approx(result["auc"], rel=1e-6)
    (tmp_path / "bad.toml").write_text(text.replace('["tensorboard"]', '["tensorbord"]'))
    from thinkjepa_cache.infra.errors import UserError

    with pytest.raises(UserError, match=r"\[grid\] trackers: --tracker 'tensorbord'"):
        load_grid(tmp_path / "bad.toml")
