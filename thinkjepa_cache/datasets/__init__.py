"""Dataset adapters by name (the pipeline's dataset.adapter)."""

from __future__ import annotations

from ..errors import UserError
from .base import DatasetAdapter
from .physion import PhysionAdapter

ADAPTERS: dict[str, type[DatasetAdapter]] = {"physion": PhysionAdapter}


def get_adapter(name: str) -> DatasetAdapter:
    if name not in ADAPTERS:
        raise UserError(f"unknown dataset adapter '{name}' (known: {', '.join(sorted(ADAPTERS))})")
    return ADAPTERS[name]()
