"""Stand-in transforms (see torchvision/__init__.py): names to import, none to call."""

from . import v2  # noqa: F401
