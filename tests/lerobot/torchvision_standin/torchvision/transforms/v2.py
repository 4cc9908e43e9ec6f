"""Stand-in v2 transforms (see torchvision/__init__.py): `Transform` is a base class that cannot run."""

import types


class Transform:
    def __init__(self, *args, **kwargs):
        raise ImportError("torchvision.transforms.v2.Transform is not available in the test stand-in")


functional = types.SimpleNamespace()
