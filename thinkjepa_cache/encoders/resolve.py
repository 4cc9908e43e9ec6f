"""Which checkpoints a build uses: `--models paper|tiny|DIR` plus `--vjepa` / `--vlm` overrides.

The identity recorded in the store is the hub id with its resolved commit, or, for a local folder,
a sha256 over its weight files, so a store always says exactly which weights made it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from ..errors import UserError
from ..pipeline import Pipeline


@dataclass(frozen=True)
class ModelChoice:
    vjepa: str  # hub id or folder
    vlm: str
    kind: str  # paper | tiny | dir


def resolve_models(pipe: Pipeline, models: str | None, vjepa: str | None = None, vlm: str | None = None) -> ModelChoice:
    models = models or pipe.dataset.default_models
    if models == "paper":
        choice = ModelChoice(pipe.vjepa.model, pipe.vlm.model, "paper")
    elif models == "tiny":
        from .tiny import make_tiny_models

        vj, qw = make_tiny_models()
        choice = ModelChoice(str(vj), str(qw), "tiny")
    else:
        d = Path(models)
        if not d.is_dir():
            raise UserError(f"--models must be paper, tiny or a folder holding vjepa/ and vlm/ model folders; {d} is none")
        subs = {p.name: p for p in d.iterdir() if p.is_dir()}
        vj = next((subs[n] for n in ("vjepa", "vjepa2", "vjepa2-tiny") if n in subs), None)
        qw = next((subs[n] for n in ("vlm", "qwen3vl", "qwen3vl-tiny") if n in subs), None)
        if vj is None or qw is None:
            raise UserError(f"{d}: expected model folders 'vjepa' and 'vlm' inside (found: {', '.join(sorted(subs)) or 'nothing'})")
        choice = ModelChoice(str(vj), str(qw), "dir")
    return ModelChoice(vjepa or choice.vjepa, vlm or choice.vlm, choice.kind)


def weights_identity(name_or_path: str, config) -> dict:
    """{"id", "revision"} for hub ids, {"path", "sha256"} for local folders."""
    p = Path(name_or_path)
    if p.is_dir():
        h = hashlib.sha256()
        for f in sorted(p.glob("*.safetensors")) + sorted(p.glob("*.bin")):
            h.update(f.name.encode())
            with open(f, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        return {"id": p.name, "sha256": h.hexdigest()}
    return {"id": name_or_path, "revision": getattr(config, "_commit_hash", None) or "unknown"}
