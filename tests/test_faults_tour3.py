"""The third fault tour (issue 46), one row per finding, on the newest surfaces: collect, LeRobot input,
plan, planning grids, import-release. Each asserts the outcome (exit code, files kept or untouched, nothing
read outside the dataset's root, no folder locked), not the wording.

The data are small and real: a LeRobot v3.0 dataset that `collect` records from a 32x32 dot env with a
goal image and no state (tests/lerobot/policies.py), built with the generic `lerobot` pipeline and the
tiny models, and a one-epoch rollout run on it."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from conftest import run_captured
from datautil import small_pipeline
from thinkjepa_cache.envs.collect import CollectOptions, collect

pytestmark = pytest.mark.integration

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE / "lerobot"))  # gymnasium imports `policies` for the thinkjepa-test/* envs
BIN = Path(sys.executable).parent
DOTS = "policies:thinkjepa-test/GoalDotEnv-v0"
SMALL = ["--dim", "32", "--depth", "1", "--heads", "2", "--epochs", "1", "--no-progress"]


def cache(*args):
    from thinkjepa_cache.cli import main

    return run_captured(main, args)


def train(*args):
    from thinkjepa_train.cli import main

    return run_captured(main, args)


def tree(folder: Path) -> dict[str, str]:
    """sha256 of every file under a folder ({} when it does not exist)."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()} if folder.exists() else {}


@pytest.fixture(scope="module")
def dots(tmp_path_factory):
    """A collected LeRobot dataset (8 episodes, no state), its store built by `build --dataset lerobot`
    (a copy of the shipped generic pipeline, shrunk for the tiny models), and a rollout run fitted on it
    with the store given as a relative path."""
    tmp = tmp_path_factory.mktemp("tour3")
    collect(tmp / "data", CollectOptions(env=DOTS, episodes=8, seed=0))
    pipe = small_pipeline(tmp, "lerobot", {"max_enc_tokens = 512": "max_enc_tokens = 256"})
    code, out, err = cache("build", "--dataset", pipe, "--root", tmp / "data", "--store", tmp / "dots.zarr",
                           "--models", "tiny", "--no-progress", "--decode-workers", "0")
    assert code == 0, out + err
    cwd = os.getcwd()
    os.chdir(tmp)
    try:  # `fit --store dots.zarr` from the store's folder: the run must still find it from anywhere
        code, out, err = train("fit", "--store", "dots.zarr", "--out", "run", *SMALL)
    finally:
        os.chdir(cwd)
    assert code == 0, out + err
    return {"root": tmp / "data", "pipe": pipe, "store": tmp / "dots.zarr", "run": tmp / "run", "tmp": tmp}


def lerobot_copy(dots, tmp_path: Path, **info_changes) -> Path:
    """A copy of the collected dataset with meta/info.json edited (no manifest.parquet)."""
    root = tmp_path / "ds"
    shutil.copytree(dots["root"], root, ignore=shutil.ignore_patterns(".episodes", "collect.json"))
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info.update(info_changes)
    info_path.write_text(json.dumps(info))
    return root


def build(dots, root: Path, store: Path):
    return cache("build", "--dataset", dots["pipe"], "--root", root, "--store", store, "--models", "tiny",
                 "--no-progress", "--decode-workers", "0")


# ---- reads outside the dataset root ----------------------------------------------------------------------
def test_the_generic_lerobot_pipeline_builds_a_dataset_without_state(dots):
    from thinkjepa_cache.store import Store

    header = Store.open(str(dots["store"])).header
    assert header.pipeline.dataset.adapter == "lerobot" and header.pipeline.dataset.state_dim == 0
    assert "state" not in header.dims.targets and "actions" in header.dims.targets


@pytest.mark.parametrize("where", ["relative", "absolute", "passwd"])
def test_a_data_path_outside_the_root_is_refused_and_never_read(where, dots, tmp_path):
    outside = tmp_path / "outside"  # a real data file, where the template points: reading it would build samples
    shutil.copytree(dots["root"] / "data", outside / "data")
    template = {"relative": "../outside/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                "absolute": str(outside) + "/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                "passwd": "/etc/passwd"}[where]
    root = lerobot_copy(dots, tmp_path, data_path=template)
    shutil.rmtree(root / "data")  # the only data lie outside
    code, out, err = build(dots, root, tmp_path / "s.zarr")
    assert code == 2 and not (tmp_path / "s.zarr").exists(), out + err
    assert "root:x:" not in err  # /etc/passwd's contents are not quoted: the file was never opened


def test_a_video_path_outside_the_root_is_refused(dots, tmp_path):
    root = lerobot_copy(dots, tmp_path, video_path="../../{video_key}/file-{file_index:03d}.mp4")
    code, out, err = build(dots, root, tmp_path / "s.zarr")
    assert code == 2 and not (tmp_path / "s.zarr").exists(), out + err


def test_a_data_path_template_with_an_unknown_field_is_a_user_error(dots, tmp_path):
    root = lerobot_copy(dots, tmp_path, data_path="data/chunk-{chunk_index:03d}/{shard}.parquet")
    code, out, err = build(dots, root, tmp_path / "s.zarr")
    assert code == 2 and "this is a bug" not in err and not (tmp_path / "s.zarr").exists(), err


# ---- overwrites what it did not check --------------------------------------------------------------------
def test_plan_out_refuses_a_folder_that_is_not_its_own_and_a_file(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "plan.json").write_text("my own notes")
    (mine / "latent-cost.png").write_bytes(b"my picture")
    (mine / "thesis.tex").write_text("do not touch")
    before = tree(mine)
    code, _, err = train("plan", "--baseline", "random", "--episodes", 1, "--max-steps", 1, "--out", mine)
    assert code == 2 and tree(mine) == before, err
    (tmp_path / "file").write_text("a file")
    code, _, err = train("plan", "--baseline", "random", "--episodes", 1, "--max-steps", 1, "--out", tmp_path / "file")
    assert code == 2 and (tmp_path / "file").read_text() == "a file", err


def test_plan_out_replaces_only_its_own_earlier_plan(tmp_path):
    out = tmp_path / "plan"
    assert train("plan", "--baseline", "random", "--episodes", 2, "--max-steps", 1, "--out", out)[0] == 0
    assert {p.name for p in out.iterdir()} == {"plan.json", "latent-cost.png", "episode-000.mp4", "episode-001.mp4"}
    code, _, err = train("plan", "--baseline", "random", "--episodes", 1, "--max-steps", 2, "--out", out)
    assert code == 0, err
    assert {p.name for p in out.iterdir()} == {"plan.json", "latent-cost.png", "episode-000.mp4"}  # no stale video
    assert json.loads((out / "plan.json").read_text())["max_steps"] == 2


# ---- a planning grid finished with nothing ---------------------------------------------------------------
PLAN_GRIDS = [  # [plan] -> refused (exit 2) before any cell trains
    ("no-episodes", 'episodes = 0'),
    ("no-samples", 'samples = 0'),
    ("elites-over-samples", 'samples = 4\nelites = 8'),
    ("execute-over-horizon", 'execute = 9'),
    ("negative-seed", 'seed = -1'),
    ("env-kwargs-not-json", "env_kwargs = '{size: 5'"),
    ("horizon-not-a-block-multiple", 'horizon = 5'),
    ("env-kwargs-the-env-rejects", 'env = "policies:thinkjepa-test/NoisyDotEnv-v0"\nenv_kwargs = \'{"size": 7}\''),
    ("env-without-a-goal-image", 'env = "policies:thinkjepa-test/DotEnv-v0"'),
]


@pytest.mark.parametrize("name,plan", PLAN_GRIDS, ids=[p[0] for p in PLAN_GRIDS])
def test_a_planning_grid_with_a_bad_plan_section_stops_before_any_cell(name, plan, dots, tmp_path):
    grid = tmp_path / "g.toml"
    grid.write_text(f'[grid]\nseeds = [0]\nmetrics = ["success@cem"]\n\n[base]\ndim = 32\ndepth = 1\nheads = 2\nepochs = 1\n\n'
                    f'[rows.film]\n\n[plan]\nsolvers = ["cem"]\nenv = "{DOTS}"\nhorizon = 8\n{plan}\n')
    code, _, err = train("grid", "run", grid, "--store", dots["store"], "--out", tmp_path / "out")
    assert code == 2, err
    assert not (tmp_path / "out" / "runs").exists()  # no cell ran


# ---- user mistakes reported as our bugs ------------------------------------------------------------------
def _policy(name: str) -> str:
    return f"policies:{name}"


USER_MISTAKES = [  # collect argv -> exit 2, nothing written (the out folder never made)
    ("env-module-missing", ["--env", "no_such_module_xyz:Thing-v0"]),
    ("env-kwargs-negative-size", ["--env-kwargs", '{"size": -5}']),
    ("env-kwargs-zero-size", ["--env-kwargs", '{"size": 0}']),
    ("env-kwargs-odd-size", ["--env-kwargs", '{"size": 7}']),
    ("discrete-actions", ["--env", "policies:thinkjepa-test/DiscreteDotEnv-v0"]),
    ("policy-not-callable", ["--env", DOTS, "--policy", _policy("not_callable")]),
    ("policy-module-missing", ["--env", DOTS, "--policy", "no_such_module_xyz:policy"]),
    ("policy-factory-raises", ["--env", DOTS, "--policy", _policy("factory_raises")]),
    ("negative-seed", ["--seed", "-1"]),
    ("action-repeat-with-own-policy", ["--env", DOTS, "--policy", _policy("raising"), "--action-repeat", "3"]),
]


@pytest.mark.parametrize("name,argv", USER_MISTAKES, ids=[m[0] for m in USER_MISTAKES])
def test_a_user_mistake_at_collect_is_exit_2_and_writes_nothing(name, argv, tmp_path):
    code, _, err = cache("collect", "--out", tmp_path / "c", "--episodes", 2, "--no-progress", *argv)
    assert code == 2 and "this is a bug" not in err, err
    assert not (tmp_path / "c").exists()  # no collect.json: the folder is not locked to these options


@pytest.mark.parametrize("policy", ["raising", "wrong_shape", "out_of_range"])
def test_a_policy_that_fails_or_returns_a_bad_action_is_the_users_line_and_records_no_half_episode(policy, tmp_path):
    code, _, err = cache("collect", "--out", tmp_path / "c", "--env", DOTS, "--episodes", 2, "--no-progress",
                         "--policy", _policy(policy))
    assert code == 2 and "this is a bug" not in err, err
    assert not list((tmp_path / "c" / ".episodes").glob("*.npz"))  # nothing half-recorded kept as an episode


def test_out_of_range_actions_are_clipped_and_counted_only_when_asked(tmp_path):
    code, out, err = cache("collect", "--out", tmp_path / "c", "--env", DOTS, "--episodes", 1, "--max-steps", 4,
                           "--no-progress", "--policy", _policy("out_of_range"), "--clip-actions")
    assert code == 0, err
    actions = pq.read_table(tmp_path / "c" / "data/chunk-000/file-000.parquet").to_pydict()["action"]
    assert max(abs(v) for a in actions for v in a) == 1.0 and "4 actions clipped" in out


@pytest.mark.parametrize("argv", [["--env", "no_such_module_xyz:Thing-v0"], ["--seed", "-1"],
                                  ["--env", "policies:thinkjepa-test/DiscreteDotEnv-v0"],
                                  ["--env-kwargs", '{"size": -5}']], ids=["env-module", "seed", "discrete", "kwargs"])
def test_a_user_mistake_at_plan_is_exit_2_and_writes_nothing(argv, tmp_path):
    code, _, err = train("plan", "--baseline", "random", "--out", tmp_path / "p", "--episodes", 1, *argv)
    assert code == 2 and "this is a bug" not in err and not (tmp_path / "p").exists(), err


def test_import_release_refuses_a_text_file_a_bad_heads_no_args_and_a_mistyped_ignore_arg(tmp_path):
    from trainutil import release_checkpoint
    from thinkjepa_train.data.synthetic import write_synthetic_store

    store = write_synthetic_store(tmp_path / "t.zarr", task="trajectory", n=16)
    base = ["--store", store, "--profile", "release-v1", "--out", tmp_path / "run"]
    (tmp_path / "notes.pt").write_text("these are not weights\n")
    doc = release_checkpoint(32, 32, 16, 2, 4, 16)
    torch.save(doc, tmp_path / "ok.pt")
    bare = {k: v for k, v in doc.items() if k != "args"}
    torch.save(bare, tmp_path / "bare.pt")
    for argv in (["notes.pt", "--heads", 2], ["ok.pt", "--heads", -2], ["bare.pt", "--heads", 2],
                 ["ok.pt", "--heads", 2, "--ignore-arg", "epochz"]):
        code, _, err = train("import-release", tmp_path / argv[0], *argv[1:], *base)
        assert code == 2 and "this is a bug" not in err and not (tmp_path / "run").exists(), (argv, err)
    code, _, err = train("import-release", tmp_path / "bare.pt", "--heads", 2, "--without-args", *base)
    assert code == 0, err  # said out loud: the profile's options, nothing to check them against


# ---- bad data accepted silently --------------------------------------------------------------------------
def test_a_stale_manifest_in_the_root_is_refused_after_collect_extends_the_dataset(dots, tmp_path):
    root = tmp_path / "data"
    collect(root, CollectOptions(env=DOTS, episodes=4, seed=0))
    assert cache("manifest", "--dataset", dots["pipe"], "--root", root)[0] == 0
    collect(root, CollectOptions(env=DOTS, episodes=6, seed=0))  # two more episodes, the manifest now stale
    code, _, err = build(dots, root, tmp_path / "s.zarr")
    assert code == 2 and not (tmp_path / "s.zarr").exists(), err


def test_collect_refuses_to_shrink_a_collection_and_leaves_it_untouched(tmp_path):
    root = tmp_path / "data"
    collect(root, CollectOptions(env=DOTS, episodes=3, max_steps=4, seed=0))
    before = tree(root)
    code, _, err = cache("collect", "--out", root, "--env", DOTS, "--episodes", 1, "--max-steps", 4, "--no-progress")
    assert code == 2 and tree(root) == before, err


def test_fps_that_disagrees_with_the_video_is_refused(dots, tmp_path):
    root = lerobot_copy(dots, tmp_path, fps=30)  # the camera's video.fps (and the stream) say 5
    code, _, err = build(dots, root, tmp_path / "s.zarr")
    assert code == 2 and not (tmp_path / "s.zarr").exists(), err
    root = tmp_path / "ds2"
    shutil.copytree(tmp_path / "ds", root)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.image"]["info"]["video.fps"] = 30  # info.json consistent, the stream is not
    (root / "meta" / "info.json").write_text(json.dumps(info))
    code, out, err = build(dots, root, tmp_path / "s2.zarr")
    assert code == 3 and "fps" in out + err, out + err  # every sample a recorded failure with its reason


def _rewrite_data(root: Path, change) -> None:
    path = root / "data/chunk-000/file-000.parquet"
    cols = pq.read_table(path).to_pydict()
    change(cols)
    import pyarrow as pa

    pq.write_table(pa.table(cols), path)


def test_swapped_timestamps_and_an_action_wider_than_info_json_are_recorded_sample_failures(dots, tmp_path):
    def swap(cols):
        cols["timestamp"][2], cols["timestamp"][3] = cols["timestamp"][3], cols["timestamp"][2]

    def widen(cols):
        cols["action"] = [[*a, 0.0] for a in cols["action"]]

    for name, change in (("swap", swap), ("widen", widen)):
        root = tmp_path / name
        shutil.copytree(dots["root"], root, ignore=shutil.ignore_patterns(".episodes", "collect.json"))
        _rewrite_data(root, change)
        code, out, err = build(dots, root, tmp_path / f"{name}.zarr")
        assert code == 3, out + err
        from thinkjepa_cache.store import Store

        failed = Store.open(str(tmp_path / f"{name}.zarr")).failures()
        assert failed and all("not finite" not in why for why in failed.values()), failed


# ---- where things are ------------------------------------------------------------------------------------
def test_a_run_fitted_with_a_relative_store_opens_from_any_folder_and_plan_takes_store(dots, tmp_path):
    cfg = json.loads((dots["run"] / "config.json").read_text())["config"]
    assert Path(cfg["store"]).is_absolute()
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        code, _, err = train("eval", "--run", os.path.relpath(dots["run"], tmp_path), "--split", "train")
        assert code == 0, err
        moved = tmp_path / "moved.zarr"
        shutil.copytree(dots["store"], moved)
        code, _, err = train("plan", "--run", dots["run"], "--store", "moved.zarr", "--env", DOTS, "--models", "tiny",
                             "--episodes", 1, "--max-steps", 1, "--no-video", "--out", "p")
        assert code == 0 and (tmp_path / "p" / "plan.json").is_file(), err
    finally:
        os.chdir(cwd)


def test_manifest_list_names_only_datasets_that_build(tmp_path):
    code, out, _ = cache("manifest", "--list")
    assert code == 0
    from thinkjepa_cache.datasets import available_datasets, resolve_pipeline

    for name in available_datasets():
        resolve_pipeline(name)  # every listed dataset (lerobot included) has its pipeline
    assert "lerobot" in available_datasets()


def _script(name: str, *args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / name), *map(str, args)], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


def test_third_party_start_up_noise_stays_off_the_error_line(tmp_path):
    env = {"PYTHONPATH": f"{HERE / 'lerobot'}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    res = _script("thinkjepa-cache", "collect", "--out", tmp_path / "c", "--env", "policies:thinkjepa-test/NoisyDotEnv-v0",
                  "--env-kwargs", '{"size": 7}', "--no-progress", env=env)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert res.stdout == "", res.stdout  # neither the renderer's lines nor pybullet's build time
    res = _script("thinkjepa-train", "plan", "--baseline", "random", "--seed", "-1", "--out", tmp_path / "p")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "pybullet" not in res.stdout, res


# ---- a resume that failed once: every moment of an epoch's commit ----------------------------------------
class Killed(BaseException):
    """Stands for SIGKILL at one moment: nothing after it runs (not an Exception, so no handler records it)."""


def _kill_at(monkeypatch, moment: str) -> None:
    """Arrange one death at `moment` of the first epoch's end (best, then last, then the eval row)."""
    from thinkjepa_train.training import checkpoint, run_folder

    calls = {"save": 0, "write": 0}
    real_save, real_atomic, real_write = checkpoint.save, checkpoint.atomic_write, run_folder.Log.write

    def save(run, name, *a, **k):
        calls["save"] += 1
        if moment == "between-best-and-last" and calls["save"] == 2:
            raise Killed
        return real_save(run, name, *a, **k)

    def atomic(path, data):
        if moment == "weights-written-record-not" and Path(path).name == "best.json":
            raise Killed
        return real_atomic(path, data)

    def write(self, **row):
        if row.get("kind") == "eval" and moment in ("after-last-before-log", "mid-log-line"):
            if moment == "mid-log-line":
                with open(self.path, "a") as f:
                    f.write('{"step": 3, "epoch": 0, "kind": "ev')
            raise Killed
        return real_write(self, **row)

    monkeypatch.setattr(checkpoint, "save", save)
    monkeypatch.setattr(checkpoint, "atomic_write", atomic)
    monkeypatch.setattr(run_folder.Log, "write", write)


@pytest.mark.parametrize("moment", ["weights-written-record-not", "between-best-and-last", "after-last-before-log",
                                    "mid-log-line"])
def test_a_fit_killed_at_any_moment_of_an_epochs_commit_resumes_to_the_same_run(moment, tmp_path, monkeypatch):
    """The window behind the grid rerun that failed once in 11 (issue 46): a kill between an epoch's
    checkpoint files and its log row left a folder the resume refused ("its last checkpoint is gone") or
    could not load (weights newer than their record). Each moment, then a resume: the same weights as an
    uninterrupted run and one eval row per epoch."""
    from safetensors.torch import load_file

    from thinkjepa_train.config.settings import TrainConfig
    from thinkjepa_train.data.synthetic import write_synthetic_store
    from thinkjepa_train.training.fit import fit

    syn = write_synthetic_store(tmp_path / "syn.zarr", n=24)
    cfg = TrainConfig(store=str(syn), epochs=2, dim=32, depth=1, heads=2, log_every=1000, batch_size=8)
    fit(cfg, tmp_path / "clean", progress=False, echo=lambda *a: None)
    with monkeypatch.context() as m:
        _kill_at(m, moment)
        with pytest.raises(Killed):
            fit(cfg, tmp_path / "cut", progress=False, echo=lambda *a: None)
    done = fit(cfg, tmp_path / "cut", resume=True, progress=False, echo=lambda *a: None)
    assert done.finished
    a, b = load_file(tmp_path / "clean" / "last.safetensors"), load_file(tmp_path / "cut" / "last.safetensors")
    for k in a:
        if k.startswith(("model.", "optim.")):
            assert torch.equal(a[k], b[k]), k
    rows = [json.loads(line) for line in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows if r["kind"] == "eval"] == [0, 1]
    assert not list((tmp_path / "cut").glob("*.prev.safetensors"))
