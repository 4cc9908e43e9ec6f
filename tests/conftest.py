"""Shared fixtures: a small simulated dataset, made once per session, and an in-process CLI runner."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest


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
    from thinkjepa_cache.simulate.dataset import SimOptions, simulate_dataset

    root = tmp_path_factory.mktemp("sim") / "physion-sim"
    simulate_dataset(root, SimOptions(per_scenario=4, seed=0), workers=2)
    return root
