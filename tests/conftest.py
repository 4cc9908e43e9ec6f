"""Shared fixtures (a small simulated dataset, made once per session, and an in-process CLI runner) and
the test tiers (docs/testing.md): every test file declares one tier with `pytestmark`, and a unit test
may not use the fixtures that simulate data or build stores, nor start the CLI in a subprocess."""

from __future__ import annotations

import os
import socket
import sys
import tempfile
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent  # tests/: shared helpers, fixtures' data (lerobot/, plugins/)
REPO = TESTS.parent

# Tiny models are made once per test session in a private folder, never in the user's cache.
os.environ["THINKJEPA_HOME"] = tempfile.mkdtemp(prefix="thinkjepa-test-home-")
if os.environ.get("PYTEST_XDIST_WORKER"):  # parallel test processes (docs/testing.md): one core each, and the
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # CLI subprocesses they start inherit it


TIERS = ("unit", "integration", "slow", "gpu")  # a file's tier; `slow` may also mark single tests of a file
# fixtures that simulate a dataset, build a store or start a server: not in the unit tier
HEAVY_FIXTURES = {"sim_root", "sim_store", "tiny_models", "cue_store", "s3", "egodex", "egodex_store", "traj_store",
                  "syn", "store", "fit_store", "exact_store", "v1_store", "imported", "trained", "scored", "tampered",
                  "clips", "slurm", "local_torchrun"}


def file_tier(module) -> str | None:
    """The tier a test module declares in its `pytestmark` (one of TIERS), None if it declares none."""
    marks = getattr(module, "pytestmark", [])
    marks = marks if isinstance(marks, list) else [marks]
    found = [m.name for m in marks if m.name in TIERS]
    return found[0] if len(found) == 1 else None


def pytest_collection_modifyitems(config, items):
    """Refuse a test whose file declares no tier, and a unit test that uses a heavy fixture."""
    bad = []
    for item in items:
        tier = file_tier(item.module)
        if tier is None:
            bad.append(f"{item.nodeid}: its file declares no tier (pytestmark = pytest.mark.<{'|'.join(TIERS)}>)")
        elif tier == "unit" and HEAVY_FIXTURES & set(item.fixturenames):
            heavy = sorted(HEAVY_FIXTURES & set(item.fixturenames))
            bad.append(f"{item.nodeid}: a unit test may not use {heavy} (move it to an integration file)")
    if bad:
        raise pytest.UsageError("test tiers (docs/testing.md):\n  " + "\n  ".join(bad))


@pytest.fixture(autouse=True)
def _unit_tests_start_no_cli(request, monkeypatch):
    """In the unit tier, starting a thinkjepa command (or any Python) in a subprocess is an error."""
    if file_tier(request.module) != "unit":
        yield
        return
    import subprocess

    real = subprocess.Popen.__init__

    def refuse(self, args, *a, **k):
        argv = [args] if isinstance(args, (str, bytes)) else list(args)
        if any("thinkjepa" in str(x) or "python" in str(x) for x in argv):
            raise AssertionError(f"a unit test started a subprocess {argv[:3]}: move it to an integration file")
        return real(self, args, *a, **k)

    monkeypatch.setattr(subprocess.Popen, "__init__", refuse)
    yield


def run_main(main, args: list[str], capsys) -> tuple[int, str, str]:
    """Run a console-script main() in-process; returns (exit code, stdout, stderr)."""
    old = sys.argv
    sys.argv = ["prog", *map(str, args)]
    code = 0
    try:
        main()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = old
    out = capsys.readouterr()
    return code, out.out, out.err


def run_captured(main, args) -> tuple[int, str, str]:
    """run_main with the output captured by redirection, for module-scoped fixtures (they cannot use capsys)."""
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):

        class Capture:  # run_main's capsys: the text written so far
            def readouterr(self):
                return type("R", (), {"out": out.getvalue(), "err": err.getvalue()})()

        return run_main(main, [str(a) for a in args], Capture())


@pytest.fixture
def cache_cli(capsys):
    from thinkjepa_cache.cli import main

    return lambda *args: run_main(main, list(args), capsys)


@pytest.fixture(scope="session")
def syn(tmp_path_factory) -> Path:
    """The default synthetic store (thinkjepa_train.data.synthetic: the real stage-one format), made once per
    session and shared: read it, never change it (copy it first)."""
    from thinkjepa_train.data.synthetic import write_synthetic_store

    return write_synthetic_store(tmp_path_factory.mktemp("syn") / "syn.zarr")


@pytest.fixture(scope="session")
def sim_root(tmp_path_factory) -> Path:
    """24 simulated trials (6 scenarios x 4), 48 frames at 64x64: the shared small dataset."""
    import subprocess

    root = tmp_path_factory.mktemp("sim") / "physion-sim"
    subprocess.run([sys.executable, "-m", "thinkjepa_cache", "simulate", "--out", str(root), "--per-scenario", "4",
                    "--seed", "0", "--workers", "2", "--no-progress"], check=True, capture_output=True)
    return root


@pytest.fixture(scope="session")
def pipe():
    from thinkjepa_cache.datasets import resolve_pipeline

    return resolve_pipeline("physion-sim")


@pytest.fixture(scope="session")
def tiny_models(pipe):
    import torch

    from thinkjepa_cache.build.builder import Models
    from thinkjepa_cache.encoders.resolve import resolve_models

    return Models(resolve_models(pipe, "tiny"), pipe, torch.device("cpu"), torch.float32)


def sim_rows(root, pipe):
    from thinkjepa_cache.datasets.manifest import load_rows

    return load_rows(pipe, root, None)[1]


@pytest.fixture(scope="session")
def sim_store(sim_root, pipe, tiny_models, tmp_path_factory):
    """The simulated dataset built once with the tiny models."""
    from thinkjepa_cache.build.builder import run_build

    path = tmp_path_factory.mktemp("store") / "cache.zarr"
    res = run_build(pipe, sim_rows(sim_root, pipe), sim_root, path, tiny_models, decode_workers=0)
    assert res.committed == 24 and not res.failed
    return path


def atomic_conditional_puts():
    """Make moto's object PUTs one at a time, as S3 makes a conditional put (If-None-Match: *) atomic: moto
    checks the condition and then writes, two steps that concurrent requests interleave, so two writers could
    both create one lease record (a flake this suite hit under load). Returns the undo."""
    import threading

    from moto.s3.responses import S3Response

    lock, original = threading.Lock(), S3Response._key_response

    def one_put_at_a_time(self, request, full_url):
        if request.method != "PUT":
            return original(self, request, full_url)
        with lock:
            return original(self, request, full_url)

    S3Response._key_response = one_put_at_a_time
    return lambda: setattr(S3Response, "_key_response", original)


@pytest.fixture(scope="session")
def s3(tmp_path_factory):
    """A moto S3 server on 127.0.0.1 and the environment a user would set for it (AWS_ENDPOINT_URL and keys);
    yields a function making a fresh bucket URL."""
    pytest.importorskip("s3fs")
    from moto.server import ThreadedMotoServer

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    unpatch = atomic_conditional_puts()
    server.start()
    env = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import s3fs

    count = iter(range(1000))

    def bucket() -> str:
        name = f"bucket-{next(count)}"
        s3fs.S3FileSystem(skip_instance_cache=True).mkdir(name)
        return f"s3://{name}/cache.zarr"

    yield bucket
    server.stop()
    unpatch()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
