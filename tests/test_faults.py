"""Faults as a user and an operator meet them: every usage error of every command through the installed
console scripts, and a table of runtime faults (disk full, corrupt chunks, non-finite data, damaged run
records, storage down, paths outside the root, a pipeline too big for memory), each asserting the exit
code, the one line, no traceback, and that nothing committed changed."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from conftest import run_main
from thinkjepa_train.data.synthetic import write_synthetic_store

pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent
SMALL = ["--dim", "32", "--depth", "2", "--heads", "2", "--epochs", "1", "--no-progress"]


def snapshot(folder: Path) -> dict[str, str]:
    """sha256 of every file under a folder (leases left out: they record who looked)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(folder).rglob("*")) if p.is_file() and ".lease" not in p.parts}


def one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


# ---- usage errors at every command, through the console scripts ----------------------------------------
def _commands():
    """(script, command words, its params) for every command of both CLIs, from the typer apps."""
    import typer.main

    from thinkjepa_cache.cli import app as cache_app
    from thinkjepa_train.cli import app as train_app

    out = []

    def walk(script, group, prefix):
        for name, cmd in group.commands.items():
            if hasattr(cmd, "commands"):
                walk(script, cmd, [*prefix, name])
            else:
                out.append((script, [*prefix, name], cmd.params))

    walk("thinkjepa-cache", typer.main.get_command(cache_app), [])
    walk("thinkjepa-train", typer.main.get_command(train_app), [])
    return out


def _is_int(param) -> bool:
    """An integer option, in click's params (`type`) or in the params of the click that typer >= 0.29 carries."""
    kind = getattr(param, "type", None)
    if kind is not None:
        return getattr(kind, "name", "") == "integer"
    try:
        bare = param.bare_type()  # the annotation: a type, or its text under postponed annotations
    except Exception:
        return False
    return bare is int or (isinstance(bare, str) and bare.replace("Optional[", "").split("|")[0].strip(" ]") == "int")


def _usage_cases():
    cases = []
    for script, words, params in _commands():
        cases.append((script, [*words, "--no-such-option"], "No such option"))
        ints = [p for p in params if p.opts and p.opts[0].startswith("--") and _is_int(p)]
        if ints:
            cases.append((script, [*words, ints[0].opts[0], "abc"], "Invalid value"))
        if any(p.required for p in params):
            cases.append((script, words, "Missing"))
    return cases


def test_every_usage_error_of_every_command_is_a_usage_line_and_exit_2(tmp_path, capsys, monkeypatch):
    """Every command of both CLIs, three kinds of mistake, through the CLIs' own main() in this process
    (the console scripts call exactly that); one case per CLI also through its installed script."""
    from thinkjepa_cache.cli import main as cache_main
    from thinkjepa_train.cli import main as train_main

    cases = _usage_cases()
    assert len(cases) > 30
    monkeypatch.chdir(tmp_path)
    mains = {"thinkjepa-cache": cache_main, "thinkjepa-train": train_main}
    bad = []
    for script, argv, fragment in cases:
        code, _, err = run_main(mains[script], argv, capsys)
        if code != 2 or "Traceback" in err or "Usage:" not in err or fragment not in err:
            bad.append(f"{script} {' '.join(argv)}: exit {code}: {err[-300:]}")
    for script in mains:  # the real console scripts, in their own processes
        script_case = next(c for c in cases if c[0] == script)
        r = subprocess.run([str(BIN / script), *script_case[1]], capture_output=True, text=True, cwd=tmp_path, timeout=120)
        if r.returncode != 2 or "Traceback" in r.stderr or script_case[2] not in r.stderr:
            bad.append(f"{script} (script) {' '.join(script_case[1])}: exit {r.returncode}: {r.stderr[-300:]}")
    assert not bad, bad
    assert not any(tmp_path.iterdir())  # nothing was written by any of them


# ---- the fault table ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained(syn, tmp_path_factory):
    """A finished run on the synthetic store."""
    run = tmp_path_factory.mktemp("faults-run") / "run"
    r = subprocess.run([str(BIN / "thinkjepa-train"), "fit", "--store", str(syn), "--out", str(run), *SMALL],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return run


def _nan_store(syn, tmp):
    """A committed sample whose stored latents hold a NaN (written through zarr: the checksum is valid)."""
    st = tmp / "nan.zarr"
    shutil.copytree(syn, st)
    arr = zarr.open_array(str(st / "vjepa" / "past"), mode="r+")
    row = arr[3]
    row.flat[0] = 0x7FC0 if arr.dtype == np.uint16 else np.nan  # bf16 NaN bits / float NaN
    arr[3] = row
    return st


def _flipped_store(sim_store, tmp):
    """Finite garbage in a raw (uncompressed) latent chunk of a real build: bytes flipped on disk."""
    st = tmp / "flipped.zarr"
    shutil.copytree(sim_store, st)
    assert not zarr.open_array(str(st / "vjepa" / "past"), mode="r").compressors[:-1]  # raw: only the checksum
    shard = st / "vjepa" / "past" / "c" / "1" / "0" / "0" / "0"
    data = bytearray(shard.read_bytes())
    for k in range(64, 96):
        data[k] ^= 0x5A
    shard.write_bytes(bytes(data))
    return st


def _truncate(run: Path, tmp: Path, name: str) -> Path:
    copy = tmp / f"damaged-{name}"
    shutil.copytree(run, copy)
    text = (copy / f"{name}.json").read_text()
    (copy / f"{name}.json").write_text(text[: len(text) // 2])  # what a full disk leaves
    return copy


FAULTS = [  # id -> (cli, argv template, exit code, fragment of the one line, the folder that must not change)
    ("fit on a NaN latent", "train", ["fit", "--store", "{nan}", "--out", "{tmp}/r", *SMALL], 1,
     "vjepa/past holds non-finite values in 1 committed sample(s): 3 (s0003)", "{nan}"),
    ("eval on a NaN latent", "train", ["eval", "--run", "{run}", "--store", "{nan}", "--split", "all"], 1,
     "non-finite values", "{run}"),
    ("fit on a flipped raw chunk", "train", ["fit", "--store", "{flipped}", "--out", "{tmp}/r", *SMALL], 1,
     "vjepa/past shard 1 (samples 8-15) cannot be read (crc32c checksum does not match)", "{flipped}"),
    ("verify a flipped raw chunk", "cache", ["verify", "{flipped}"], 1, None, "{flipped}"),
    ("fit --out an existing file", "train", ["fit", "--store", "{syn}", "--out", "{tmp}/afile", *SMALL], 2,
     "is a file, not a run folder", "{syn}"),
    ("eval a truncated best.json", "train", ["eval", "--run", "{damaged_best}", "--checkpoint", "best"], 2,
     "best.json: damaged checkpoint record", "{damaged_best}"),
    ("predict a truncated last.json", "train", ["predict", "--run", "{damaged_last}", "--out", "{tmp}/p.parquet"], 2,
     "last.json: damaged checkpoint record", "{damaged_last}"),
    ("rollout a truncated last.json", "train", ["rollout", "--run", "{damaged_last}"], 2,
     "last.json: damaged checkpoint record", "{damaged_last}"),
    ("resume a truncated last.json", "train", ["fit", "--store", "{syn}", "--out", "{damaged_last}", "--resume", *SMALL], 2,
     "last.json: damaged checkpoint record", "{damaged_last}"),
    ("info on a storage endpoint that is down", "cache", ["info", "s3://bucket/x.zarr"], 1,
     "object storage unreachable", None),
    ("fit on a storage endpoint that is down", "train", ["fit", "--store", "s3://bucket/x.zarr", "--out", "{tmp}/r", *SMALL], 1,
     "object storage unreachable", None),
    ("build on a storage endpoint that is down", "cache", ["build", "--dataset", "physion-sim", "--root", "{sim_root}",
                                                           "--store", "s3://bucket/x.zarr", "--models", "tiny",
                                                           "--no-progress"], 1, "object storage unreachable", None),
    ("verify on a storage endpoint that is down", "cache", ["verify", "s3://bucket/x.zarr"], 1,
     "object storage unreachable", None),
]


@pytest.mark.parametrize("name,cli,argv,code,fragment,unchanged", FAULTS, ids=[f[0] for f in FAULTS])
def test_fault_is_one_line_with_its_exit_code_and_nothing_committed_changes(name, cli, argv, code, fragment, unchanged,
                                                                            syn, trained, sim_root, sim_store, tmp_path,
                                                                            capsys, monkeypatch, request):
    from thinkjepa_cache.cli import main as cache_main
    from thinkjepa_train.cli import main as train_main

    names = {"syn": syn, "run": trained, "tmp": tmp_path, "sim_root": sim_root}
    text = " ".join(argv)
    if "{nan}" in text:
        names["nan"] = _nan_store(syn, tmp_path)
    if "{flipped}" in text:
        names["flipped"] = _flipped_store(sim_store, tmp_path)
    if "{damaged_best}" in text:
        names["damaged_best"] = _truncate(trained, tmp_path, "best")
    if "{damaged_last}" in text:
        names["damaged_last"] = _truncate(trained, tmp_path, "last")
    (tmp_path / "afile").write_text("not a folder\n")
    if "s3://" in text:  # nothing listens on port 1
        s3fs = pytest.importorskip("s3fs")
        monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:1")
        monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
        monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
        # one attempt: the retries a user's command makes only delay the same line (12.7 s -> 2.1 s a command)
        monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
        monkeypatch.setenv("AWS_RETRY_MODE", "standard")
        s3fs.S3FileSystem.clear_instance_cache()  # fsspec reuses filesystems made for the test S3 server
        request.addfinalizer(s3fs.S3FileSystem.clear_instance_cache)
    args = [a.format(**names) for a in argv]
    watched = Path(unchanged.format(**names)) if unchanged else None
    before = snapshot(watched) if watched else None
    got, out, err = run_main(cache_main if cli == "cache" else train_main, args, capsys)
    assert got == code, (args, out, err)
    if fragment is None:  # verify reports problems on stdout, one per damaged sample, and exits 1
        assert "unreadable (crc32c checksum does not match)" in out and "Traceback" not in out + err
    else:
        assert fragment in one_line(err), err
    if watched:
        assert snapshot(watched) == before
    if "fit" in args and "--resume" not in args and code == 1:  # no checkpoint from a failed run
        assert not list(tmp_path.glob("r/*.safetensors"))


def test_a_diverging_run_stops_on_its_non_finite_loss_and_saves_nothing_from_it(syn, tmp_path, capsys):
    """Finite inputs, an absurd learning rate: the loss overflows; the run stops naming the step and
    the batch, and no checkpoint holds the non-finite weights."""
    from thinkjepa_train.cli import main

    code, _, err = run_main(main, ["fit", "--store", syn, "--out", tmp_path / "r", "--lr", "1e30", "--head-lr", "1e30",
                                   "--warmup-steps", "1", "--schedule", "constant", "--checkpoint-every", "1",
                                   *SMALL[:-3], "--epochs", "3", "--no-progress"], capsys)
    line = one_line(err)
    assert code == 1 and "training diverged" in line and ("non-finite loss at step" in line or "not saving" in line), err
    from safetensors.torch import load_file

    for ckpt in (tmp_path / "r").glob("*.safetensors"):
        assert all(bool(np.isfinite(v.float().numpy()).all()) for v in load_file(ckpt).values()), ckpt


def test_disk_full_during_a_build_is_one_line_and_the_rerun_resumes(sim_root, sim_store, tmp_path, capsys):
    """A real ENOSPC from the kernel: the store's per-shard tables live on a 64 kB tmpfs that is full."""
    from storeutil import assert_same, contents
    from thinkjepa_cache.cli import main

    store = tmp_path / "s.zarr"
    base = ["build", "--dataset", "physion-sim", "--root", sim_root, "--store", store, "--models", "tiny", "--no-progress"]
    code, _, err = run_main(main, [*base, "--limit", "8"], capsys)
    assert code == 0, err
    small = tmp_path / "small"
    small.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(small)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root): no real full disk to test with")
    try:
        shards = store / "tables" / "shards"
        shutil.copytree(shards, small / "shards")
        shutil.rmtree(shards)
        shards.symlink_to(small / "shards")
        filler = small / "filler"
        subprocess.run(["dd", "if=/dev/zero", f"of={filler}", "bs=4k"], capture_output=True)  # every free block
        done_before = zarr.open_array(str(store / "done"), mode="r")[:].copy()
        code, _, err = run_main(main, base, capsys)
        line = one_line(err)
        assert code == 1 and "disk full writing shard 1 (samples 8-15)" in line and "rerun" in line, err
        assert (zarr.open_array(str(store / "done"), mode="r")[:] == done_before).all()  # shard 1 not committed
        filler.unlink()  # space freed: the rerun finishes
        code, out, err = run_main(main, base, capsys)
        assert code == 0 and "8 already done" in out, err
        assert_same(contents(store), contents(sim_store))
    finally:
        subprocess.run(["umount", "-l", str(small)], capture_output=True)


def _custom_pipeline(tmp_path, sim_root, **changes) -> Path:
    """physion-sim's pipeline with some values changed (a user's own .toml)."""
    import tomllib

    src = Path(__file__).resolve().parents[1] / "pipelines" / "physion-sim.toml"
    raw = tomllib.loads(src.read_text())
    for key, value in changes.items():
        section, name = key.split(".")
        raw[section][name] = value
    raw["dataset"]["data_dir"] = str(sim_root)

    def fmt(v):
        return json.dumps(v) if not isinstance(v, bool) else str(v).lower()

    text = "".join(f"[{sec}]\n" + "".join(f"{k} = {fmt(v)}\n" for k, v in body.items()) for sec, body in raw.items())
    path = tmp_path / "mine.toml"
    path.write_text(text)
    return path


BEFORE_WORK = [  # refused before any store is created
    ("a manifest path that climbs out of the root", {"video": "../../etc/passwd"}, "outside the dataset root"),
    ("an absolute manifest path elsewhere", {"video": "/etc/hostname"}, "outside the dataset root"),
    ("a manifest row naming a folder", {"video": "Collide"}, "is a folder, not a file"),
]


@pytest.mark.parametrize("name,change,fragment", BEFORE_WORK, ids=[b[0] for b in BEFORE_WORK])
def test_bad_manifest_paths_are_refused_before_any_work(name, change, fragment, sim_root, tmp_path, capsys):
    from conftest import sim_rows
    from thinkjepa_cache.cli import main
    from thinkjepa_cache.datasets import resolve_pipeline
    from thinkjepa_cache.datasets.manifest import validate_rows, write_manifest

    rows = [dict(r) for r in sim_rows(sim_root, resolve_pipeline("physion-sim"))]
    rows[2].update(change)
    manifest = tmp_path / "m.jsonl"
    write_manifest(validate_rows(rows, "test", None), manifest)
    code, _, err = run_main(main, ["build", "--dataset", "physion-sim", "--root", sim_root, "--manifest", manifest,
                                   "--store", tmp_path / "s.zarr", "--models", "tiny", "--no-progress"], capsys)
    assert code == 2 and fragment in one_line(err) and "row 2" in err, err
    assert not (tmp_path / "s.zarr").exists()


def test_an_extra_root_allows_paths_outside_the_dataset_root(sim_root, tmp_path):
    from thinkjepa_cache.infra.errors import UserError
    from thinkjepa_cache.datasets.manifest import validate_rows

    elsewhere = tmp_path / "other"
    elsewhere.mkdir()
    (elsewhere / "clip.mp4").write_bytes(b"\0")
    row = {"sample_id": "x", "split": "train", "video": str(elsewhere / "clip.mp4")}
    with pytest.raises(UserError, match="--extra-root"):
        validate_rows([row], "m", sim_root)
    assert validate_rows([row], "m", sim_root, (elsewhere,))[0]["video"] == row["video"]


def test_a_pipeline_too_big_for_memory_is_refused_before_the_store_is_made(sim_root, tmp_path, capsys):
    from thinkjepa_cache.cli import main

    pipe = _custom_pipeline(tmp_path, sim_root, **{"vlm.max_enc_tokens": 200_000_000})
    code, _, err = run_main(main, ["build", "--dataset", pipe, "--store", tmp_path / "s.zarr", "--models", "tiny",
                                   "--no-progress"], capsys)
    line = one_line(err)
    assert code == 2 and "GB of memory" in line and "vlm/enc" in line and "vlm.max_enc_tokens = 200000000" in line, err
    assert not (tmp_path / "s.zarr").exists() and not (tmp_path / "s.zarr.lease").exists()


def test_a_shard_is_only_as_big_as_the_dataset(pipe, tiny_models):
    """A huge store.shard_samples on a 24-sample dataset: one shard holds 24 samples, so the memory check
    passes; the same value checked as if the shard were full is refused."""
    import dataclasses

    from thinkjepa_cache.build.builder import check_shard_memory
    from thinkjepa_cache.infra.errors import UserError

    big = dataclasses.replace(pipe, store=dataclasses.replace(pipe.store, shard_samples=10**7))
    check_shard_memory(big, tiny_models, 24)
    with pytest.raises(UserError, match=r"GB of memory \(10000000 samples a shard"):
        check_shard_memory(big, tiny_models)


def test_object_storage_faults_are_the_same_line_from_every_command(s3, tmp_path, sim_root, monkeypatch):
    """A bucket that does not exist and missing credentials, against a real S3 API server."""
    url = s3()
    missing = url.replace("bucket-", "no-such-bucket-")
    cmds = {"info": ["thinkjepa-cache", "info", "{u}"], "verify": ["thinkjepa-cache", "verify", "{u}"],
            "fit": ["thinkjepa-train", "fit", "--store", "{u}", "--out", str(tmp_path / "r"), *SMALL],
            "build": ["thinkjepa-cache", "build", "--dataset", "physion-sim", "--root", str(sim_root), "--store", "{u}",
                      "--models", "tiny", "--no-progress"]}
    nocred = {k: v for k, v in os.environ.items() if not k.startswith(("AWS_ACCESS_KEY", "AWS_SECRET", "AWS_SESSION"))}
    nocred.update(AWS_SHARED_CREDENTIALS_FILE=str(tmp_path / "none"), AWS_CONFIG_FILE=str(tmp_path / "none"),
                  AWS_EC2_METADATA_DISABLED="true")  # off EC2 at once: botocore's metadata probe only delays the line
    for label, env, target, fragment in (("no bucket", os.environ.copy(), missing, "the bucket does not exist"),
                                         ("no credentials", nocred, url, "no credentials found")):
        lines = set()
        for name, cmd in cmds.items():
            r = subprocess.run([str(BIN / cmd[0]), *[c.format(u=target) for c in cmd[1:]]], capture_output=True,
                               text=True, env=env, timeout=300)
            line = one_line(r.stderr)
            assert r.returncode == 1 and fragment in line and target in line, (label, name, r.stderr)
            lines.add(line)
        assert len(lines) == 1, (label, lines)  # word for word the same from every command


def test_verify_uncommit_then_a_rerun_of_the_build_repairs_a_damaged_shard(sim_root, sim_store, tmp_path, capsys):
    from storeutil import assert_same, contents
    from thinkjepa_cache.cli import main

    store = _flipped_store(sim_store, tmp_path)
    code, out, _ = run_main(main, ["verify", store, "--uncommit"], capsys)
    assert code == 1 and "uncommitted shard(s) 1 (1 damaged samples)" in out, out
    code, out, err = run_main(main, ["build", "--dataset", "physion-sim", "--root", sim_root, "--store", store,
                                     "--models", "tiny", "--no-progress"], capsys)
    assert code == 0 and "8 samples written, 16 already done" in out, err
    code, out, _ = run_main(main, ["verify", store], capsys)
    assert code == 0, out
    assert_same(contents(store), contents(sim_store))


def _flip(path: Path, at: int) -> None:
    data = bytearray(path.read_bytes())
    for k in range(at, at + 8):
        data[k % len(data)] ^= 0x5A
    path.write_bytes(bytes(data))


# Each damages or loses one file; two sets of four, each kind in a shard of its own (0, 1, 2) or the samples
# table, so one rebuild per set repairs four kinds at once. (file, damage, what verify names)
DAMAGE = {
    "indexes, chunks, tables": [
        ("vjepa/past/c/0/0/0/0", lambda f: _flip(f, -8), "vjepa/past"),  # the shard index (at the end)
        ("targets/contact/c/1", Path.unlink, "targets/contact: shard 1"),  # a deleted chunk of a small array
        ("tables/shards/00002.parquet", lambda f: _flip(f, 40), "tables/shards/00002.parquet"),  # one flipped byte run
        ("tables/samples.parquet", lambda f: _flip(f, 40), "tables/samples.parquet"),  # splits, ids, sources
    ],
    "truncations and losses": [
        ("vjepa/future/c/0/0/0/0", lambda f: f.write_bytes(f.read_bytes()[:1000]), "vjepa/future"),  # truncated shard
        ("frames/past/c/1/0", Path.unlink, "frames/past: shard 1"),
        ("tables/shards/00002.parquet", Path.unlink, "tables/shards/00002.parquet"),
        ("tables/samples.parquet", lambda f: f.write_bytes(b"not parquet" * 20), "tables/samples.parquet"),
    ],
}


@pytest.mark.parametrize("kinds", DAMAGE)
def test_any_damaged_file_is_found_by_verify_and_repaired_by_uncommit_and_a_rebuild(kinds, sim_root, sim_store, tmp_path,
                                                                                       capsys):
    """Arrays of every kind, their shard indexes and the Parquet tables: verify reports each damaged or lost
    file (exit 1), `verify --uncommit` and a rerun of the build repair them, and the store then equals a
    clean build."""
    from storeutil import assert_same, contents
    from thinkjepa_cache.cli import main

    store = tmp_path / "damaged.zarr"
    shutil.copytree(sim_store, store)
    for name, damage, _ in DAMAGE[kinds]:
        damage(store / name)
    code, out, err = run_main(main, ["verify", store, "--uncommit"], capsys)
    assert code == 1 and all(says in out for _, _, says in DAMAGE[kinds]), (out, err)
    assert "uncommitted shard(s) 0, 1, 2" in out, out
    code, out, err = run_main(main, ["build", "--dataset", "physion-sim", "--root", sim_root, "--store", store,
                                     "--models", "tiny", "--no-progress"], capsys)
    assert code == 0 and "24 samples written" in out, err
    code, out, err = run_main(main, ["verify", store], capsys)
    assert code == 0, (out, err)
    assert_same(contents(store), contents(sim_store))


def test_the_boundary_maps_each_kind_of_failure_to_its_exit_code_and_one_line():
    import errno

    from thinkjepa_cache.infra.errors import RuntimeFailure, UserError, describe

    assert describe(UserError("bad manifest")) == (2, "bad manifest")
    assert describe(RuntimeFailure("corrupt")) == (1, "corrupt")
    code, line = describe(OSError(errno.ENOSPC, "No space left on device", "runs/x/last.safetensors"))
    assert code == 1 and line.startswith("disk full writing runs/x/last.safetensors") and "rerun" in line
    code, line = describe(PermissionError(errno.EACCES, "Permission denied", "/data/x.mp4"))
    assert (code, line) == (1, "Permission denied: /data/x.mp4")
    code, line = describe(KeyError("boom"))
    assert code == 1 and line.startswith("unexpected KeyError") and "--debug" in line
    wrapped = RuntimeFailure("Caught RuntimeFailure in DataLoader worker process 0.\nOriginal Traceback (most recent "
                             "call last):\n  File ...\nthinkjepa_cache.errors.RuntimeFailure: cache.zarr: shard 3 is bad\n")
    assert describe(wrapped) == (1, "cache.zarr: shard 3 is bad")  # what torch re-raises from a loader worker


def test_a_run_refuses_a_store_rebuilt_in_place_and_non_finite_weights(tmp_path, capsys):
    """eval on a run whose store was rebuilt at the same path with other data is one line (naming the
    store explicitly proceeds); a checkpoint whose weights are non-finite, with a matching hash, too."""
    from safetensors.torch import load_file, save_file

    from thinkjepa_train.training.checkpoint import sha256_file
    from thinkjepa_train.cli import main as train_main

    store, run = tmp_path / "s.zarr", tmp_path / "run"
    write_synthetic_store(store, n=16, task="contact", seed=0)
    code, _, err = run_main(train_main, ["fit", "--store", store, "--out", run, *SMALL], capsys)
    assert code == 0, err
    assert run_main(train_main, ["eval", "--run", run], capsys)[0] == 0
    shutil.rmtree(store)
    write_synthetic_store(store, n=16, task="contact", seed=1)  # other data, the same path and layout
    code, _, err = run_main(train_main, ["eval", "--run", run], capsys)
    assert code == 2 and "is not the store" in err and f"--store {store}" in err and len(err.strip().splitlines()) == 1, err
    code, _, err = run_main(train_main, ["eval", "--run", run, "--store", store], capsys)
    assert code == 0, err
    weights = run / "best.safetensors"
    tensors = load_file(str(weights))
    key = next(k for k in tensors if k.startswith("model.") and tensors[k].is_floating_point())
    tensors[key][...] = float("nan")
    save_file(tensors, str(weights))
    doc = json.loads((run / "best.json").read_text())
    (run / "best.json").write_text(json.dumps({**doc, "weights_sha256": sha256_file(weights)}))
    code, _, err = run_main(train_main, ["eval", "--run", run, "--store", store, "--checkpoint", "best"], capsys)
    assert code == 2 and "non-finite" in err and key[6:] in err and len(err.strip().splitlines()) == 1, err
