"""The package version, recorded in stores and run folders."""

__version__ = "0.1.0"
