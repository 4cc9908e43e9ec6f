"""Dataset adapters by name (the pipeline's dataset.adapter)."""

from __future__ import annotations

from ..errors import UserError
from .bair import BAIRAdapter
from .base import DatasetAdapter
from .egodex import EgoDexAdapter
from .egoexo4d import EgoExo4DAdapter
from .physion import PhysionAdapter

ADAPTERS: dict[str, type[DatasetAdapter]] = {"physion": PhysionAdapter, "egodex": EgoDexAdapter,
                                             "egoexo4d": EgoExo4DAdapter, "bair": BAIRAdapter}


def get_adapter(name: str) -> DatasetAdapter:
    if name not in ADAPTERS:
        raise UserError(f"unknown dataset adapter '{name}' (known: {', '.join(sorted(ADAPTERS))})")
    return ADAPTERS[name]()
