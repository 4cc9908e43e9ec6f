"""Package discovery, the one thing pyproject.toml cannot say: every package of both stages found (not
listed), plus the user-facing pipelines/ folder, which ships as thinkjepa_cache.pipelines (package-dir in
pyproject.toml) so `--dataset NAME` resolves from an installed wheel."""

from setuptools import find_packages, setup

setup(packages=find_packages(include=["thinkjepa_cache", "thinkjepa_cache.*", "thinkjepa_train", "thinkjepa_train.*"])
      + ["thinkjepa_cache.pipelines"])
