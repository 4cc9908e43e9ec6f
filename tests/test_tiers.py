"""The tiers stay true (docs/testing.md): every test file declares one tier, and the collection hook
refuses a file without one and a unit test that uses a heavy fixture."""

from __future__ import annotations

import ast
import types
from pathlib import Path

import pytest

from conftest import HEAVY_FIXTURES, TIERS, file_tier, pytest_collection_modifyitems

pytestmark = pytest.mark.unit

TESTS = Path(__file__).parent


def declared_tiers(path: Path) -> list[str]:
    """The tier markers in the module-level `pytestmark = ...` of a test file (read, not imported)."""
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "pytestmark" for t in node.targets):
            names = [n.attr for n in ast.walk(node.value) if isinstance(n, ast.Attribute)]
            return [n for n in names if n in TIERS]
    return []


def test_every_test_file_declares_exactly_one_tier():
    files = sorted(TESTS.rglob("test_*.py"))
    assert len(files) > 30
    bad = {p.name: declared_tiers(p) for p in files if len(declared_tiers(p)) != 1}
    assert not bad, f"declare one tier per file (pytestmark = pytest.mark.<{'|'.join(TIERS)}>): {bad}"


def item(nodeid: str, marks, fixtures=()):
    module = types.SimpleNamespace(pytestmark=marks)
    return types.SimpleNamespace(nodeid=nodeid, module=module, fixturenames=list(fixtures))


def test_a_file_without_a_tier_or_a_heavy_unit_test_stops_the_run():
    pytest_collection_modifyitems(None, [item("a.py::t", pytest.mark.unit, ["tmp_path"]),
                                         item("b.py::t", [pytest.mark.integration, pytest.mark.lowest], ["sim_store"])])
    with pytest.raises(pytest.UsageError, match=r"c.py::t: its file declares no tier"):
        pytest_collection_modifyitems(None, [item("c.py::t", [pytest.mark.lowest])])
    with pytest.raises(pytest.UsageError, match=r"d.py::t: a unit test may not use \['sim_store'\]"):
        pytest_collection_modifyitems(None, [item("d.py::t", pytest.mark.unit, ["sim_store", "tmp_path"])])
    assert file_tier(types.SimpleNamespace(pytestmark=[pytest.mark.unit, pytest.mark.integration])) is None
    assert {"sim_root", "sim_store", "cue_store", "s3"} <= HEAVY_FIXTURES


def test_a_unit_test_cannot_start_the_cli():
    import subprocess
    import sys

    with pytest.raises(AssertionError, match="a unit test started a subprocess"):
        subprocess.run([sys.executable, "-m", "thinkjepa_cache", "--help"], capture_output=True)
