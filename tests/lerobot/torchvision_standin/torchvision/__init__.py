"""A stand-in for torchvision, on the path only while LeRobot's dataset code writes or reads a dataset in
tests (the registry's torchvision cannot load beside the CPU torch wheel, docs/dependencies.md). That
code imports torchvision at module load for image transforms, which writing and reading never call;
anything else used from here raises, so a path that did need torchvision fails loudly."""

from . import transforms  # noqa: F401


def __getattr__(name):
    raise AttributeError(f"torchvision.{name} is not available in the test stand-in")
