"""The simulator's options: the one home of their defaults (the CLI, the pipelines' [simulate] section
and the dataset writer all use this dataclass). Imports no physics engine."""

from __future__ import annotations

from dataclasses import dataclass, field

from .scenarios import SCENARIOS


@dataclass
class SimOptions:
    """Options of one simulated dataset. The same options give the same trials, labels, sidecars and
    decoded frames; the mp4 bytes themselves can differ between processes (docs/simulate.md)."""

    scenarios: list[str] = field(default_factory=lambda: list(SCENARIOS))
    per_scenario: int = 8
    frames: int = 48
    fps: int = 30
    size: int = 64
    seed: int = 0
