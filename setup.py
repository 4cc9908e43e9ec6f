"""Package discovery, the one thing pyproject.toml cannot say: every package of both stages found (not
listed), plus the user-facing pipelines/ folder, which ships as thinkjepa_cache.pipelines (package-dir in
pyproject.toml) so `--dataset NAME` resolves from an installed wheel; each of its subfolders with TOMLs
(grids/, profiles/) is a subpackage with its TOMLs, so setuptools does not warn that it would ignore it."""

from pathlib import Path

from setuptools import find_packages, setup

PIPELINES = Path(__file__).parent / "pipelines"
SHIPPED = ["thinkjepa_cache.pipelines"] + sorted(f"thinkjepa_cache.pipelines.{d.name}" for d in PIPELINES.iterdir()
                                                 if d.is_dir() and any(d.glob("*.toml")))

setup(packages=find_packages(include=["thinkjepa_cache", "thinkjepa_cache.*", "thinkjepa_train", "thinkjepa_train.*"])
      + SHIPPED,
      package_data={name: ["*.toml"] for name in SHIPPED})
