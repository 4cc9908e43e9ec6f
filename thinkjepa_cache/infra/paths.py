"""Where a path that a manifest or a dataset's own metadata names really is, and whether that is inside
the folders it may read: the one confinement rule for untrusted input (docs/cli.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable


def resolve_within(rel: str, base: Path, roots: Iterable[Path]) -> tuple[Path, bool]:
    """(`rel` under `base` with symlinks and '..' followed: where the bytes really are, whether that lies
    inside one of `roots`). An absolute `rel` is taken as it is, and so is outside unless a root holds it."""
    path = (Path(base) / rel).resolve()
    return path, any(path.is_relative_to(Path(r).resolve()) for r in roots)
