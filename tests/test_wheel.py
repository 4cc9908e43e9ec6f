"""The wheel holds the whole product (issue 42): every module and package directory of both stages and
every pipeline, grid and profile TOML, built from a copy of the checkout the way `pip install .` builds
it (setuptools' PEP 517 backend), so a new subpackage cannot be left out of what users install. The
installed wheel itself runs from outside the checkout in CI (.ci/wheel)."""

from __future__ import annotations

import shutil
import warnings
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("thinkjepa_cache", "thinkjepa_train")


def _source_files() -> set[str]:
    """Paths, as the wheel names them, of every .py of both packages and every TOML under pipelines/."""
    files = {p.relative_to(REPO).as_posix() for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")
             if "__pycache__" not in p.parts}
    files |= {"thinkjepa_cache/pipelines/" + p.relative_to(REPO / "pipelines").as_posix()
              for p in (REPO / "pipelines").rglob("*.toml")}
    return files


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[set[str], list[str]]:
    """The wheel's file names, and the first lines of setuptools' "package would be ignored" warnings."""
    setuptools_build = pytest.importorskip("setuptools.build_meta")
    src = tmp_path_factory.mktemp("checkout")
    for name in ("pyproject.toml", "setup.py", "README.md"):
        if (REPO / name).exists():
            shutil.copy2(REPO / name, src / name)
    for name in (*PACKAGES, "pipelines"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    out = tmp_path_factory.mktemp("dist")
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings(record=True) as caught:
        # recorded, not raised: setuptools' warning classes do not unpickle in pytest-xdist's controller
        warnings.simplefilter("always")
        mp.chdir(src)
        name = setuptools_build.build_wheel(str(out))
    ignored = [str(w.message).strip().splitlines()[0] for w in caught
               if "absent from the `packages` configuration" in str(w.message)]
    with zipfile.ZipFile(out / name) as whl:
        return set(whl.namelist()), ignored


@pytest.fixture(scope="module")
def wheel_names(built) -> set[str]:
    return built[0]


def test_the_build_warns_of_no_folder_it_would_ignore(built):
    """Every folder that ships (the pipelines' grids/ and profiles/ too) is a declared package: setuptools'
    "Package would be ignored" box is what a user reads in `pip install .`'s output otherwise."""
    assert not built[1], built[1]


def test_every_module_and_pipeline_is_in_the_wheel(wheel_names):
    missing = sorted(_source_files() - wheel_names)
    assert not missing, f"not in the wheel: {missing}"


def test_every_package_directory_is_in_the_wheel(wheel_names):
    dirs = {p.parent.relative_to(REPO).as_posix() for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")
            if "__pycache__" not in p.parts}
    in_wheel = {n.rsplit("/", 1)[0] for n in wheel_names if "/" in n}
    assert dirs and not (dirs - in_wheel), f"package folders not in the wheel: {sorted(dirs - in_wheel)}"
    for d in dirs:  # a folder without __init__.py is not found by discovery and not importable as installed
        assert (REPO / d / "__init__.py").is_file(), f"{d} has modules but no __init__.py"


def test_the_wheel_ships_no_tests_or_checkout_files(wheel_names):
    top = {n.split("/", 1)[0] for n in wheel_names}
    assert top <= {*PACKAGES, *(t for t in top if t.endswith(".dist-info"))}, sorted(top)


def test_version_of_both_clis_is_the_installed_distributions(capsys):
    from importlib.metadata import version

    from conftest import run_main
    from thinkjepa_cache.cli import main as cache_main
    from thinkjepa_train.cli import main as train_main

    for prog, main in (("thinkjepa-cache", cache_main), ("thinkjepa-train", train_main)):
        code, out, _ = run_main(main, ["--version"], capsys)
        assert code == 0 and out.strip() == f"{prog} {version('thinkjepa')}"
