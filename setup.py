"""Package discovery, the one thing pyproject.toml cannot say: every package of both stages found (not
listed), plus the user-facing pipelines/ folder, which ships as thinkjepa_cache.pipelines (package-dir in
pyproject.toml) so `--dataset NAME` resolves from an installed wheel; its subfolders (grids/, profiles/)
are packages too, so setuptools does not warn that it would ignore them."""

from pathlib import Path

from setuptools import find_packages, setup

PIPELINES = Path(__file__).parent / "pipelines"

setup(packages=find_packages(include=["thinkjepa_cache", "thinkjepa_cache.*", "thinkjepa_train", "thinkjepa_train.*"])
      + ["thinkjepa_cache.pipelines"]
      + sorted(f"thinkjepa_cache.pipelines.{d.name}" for d in PIPELINES.iterdir() if d.is_dir() and any(d.glob("*.toml"))))
