"""The package version, recorded in stores and run folders and printed by `--version`: the installed
distribution's (pyproject.toml is its one source), so a wheel, an editable install and the store agree."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("thinkjepa")
except PackageNotFoundError:  # imported from a checkout that was never installed (pip install -e . makes it one)
    __version__ = "0+uninstalled"
