"""Shared fixtures: a small simulated dataset, made once per session, and an in-process CLI runner."""

from __future__ import annotations

import os
import socket
import sys
import tempfile
from pathlib import Path

import pytest

# Tiny models are made once per test session in a private folder, never in the user's cache.
os.environ["THINKJEPA_HOME"] = tempfile.mkdtemp(prefix="thinkjepa-test-home-")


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


@pytest.fixture
def cache_cli(capsys):
    from thinkjepa_cache.cli import main

    return lambda *args: run_main(main, list(args), capsys)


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
    from thinkjepa_cache.pipeline import resolve_pipeline

    return resolve_pipeline("physion-sim")


@pytest.fixture(scope="session")
def tiny_models(pipe):
    import torch

    from thinkjepa_cache.build import Models
    from thinkjepa_cache.encoders.resolve import resolve_models

    return Models(resolve_models(pipe, "tiny"), pipe, torch.device("cpu"), torch.float32)


def sim_rows(root, pipe):
    from thinkjepa_cache.manifest import load_rows

    return load_rows(pipe, root, None)[1]


@pytest.fixture(scope="session")
def sim_store(sim_root, pipe, tiny_models, tmp_path_factory):
    """The simulated dataset built once with the tiny models."""
    from thinkjepa_cache.build import run_build

    path = tmp_path_factory.mktemp("store") / "cache.zarr"
    res = run_build(pipe, sim_rows(sim_root, pipe), sim_root, path, tiny_models, decode_workers=0)
    assert res.committed == 24 and not res.failed
    return path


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
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
