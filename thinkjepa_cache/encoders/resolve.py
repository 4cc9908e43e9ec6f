"""Which checkpoints a build uses: `--models paper|tiny|DIR` plus `--vjepa` / `--vlm` overrides.

The identity recorded in the store is the hub id with its resolved commit, or, for a local folder,
a sha256 over its weight files, so a store always says exactly which weights made it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from ..formats.pipeline import Pipeline
from ..infra.errors import UserError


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
        from .tiny import make_tiny_models  # lazy: brings torch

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


def check_available(choice: ModelChoice, roles: tuple[str, ...] = ("vjepa", "vlm")) -> None:
    """Before any work starts: each model must be a local model folder, a hub id in the Hugging Face
    cache, or a hub id the hub answers for (from_pretrained then downloads it). Otherwise one line says
    which model is missing, where it was looked for, and how to get it (an offline cluster node)."""
    for role in roles:
        name, label, flag = {"vjepa": (choice.vjepa, "V-JEPA 2", "--vjepa"), "vlm": (choice.vlm, "Qwen3-VL", "--vlm")}[role]
        path = Path(name)
        if path.is_dir():
            if not (path / "config.json").is_file():
                raise UserError(f"{label} folder {path} holds no config.json: not a saved model folder")
            continue
        if path.is_absolute() or name.startswith(".") or name.count("/") != 1:
            raise UserError(f"{label} model {name!r} is neither a model folder nor a hub id (owner/name)")
        from huggingface_hub import constants, try_to_load_from_cache

        if isinstance(try_to_load_from_cache(name, "config.json"), str):
            continue
        if constants.HF_HUB_OFFLINE:
            why = "HF_HUB_OFFLINE is set"
        else:
            try:
                from huggingface_hub import HfApi

                HfApi().model_info(name, timeout=10)
                continue  # reachable: from_pretrained downloads it into the cache
            except Exception as e:  # no network, DNS, proxy, 404: all mean it cannot be had from here
                why = f"the hub cannot be reached from here ({type(e).__name__})"
        raise UserError(f"{label} model {name} is not in the Hugging Face cache ({constants.HF_HUB_CACHE}) and {why}; "
                        f"download it on a connected machine (`hf download {name}`) and copy that cache here, "
                        f"or pass --models DIR (folders vjepa/ and vlm/) or {flag} FOLDER")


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
