"""Checkpoints: `<name>.safetensors` (weights, optimizer tensors, RNG) + `<name>.json` (config, step,
metrics, store fingerprint, the weights' sha256). Both are written to temporary files and renamed;
the JSON goes last and names the weights' hash, so a half-written checkpoint is detected on load."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from thinkjepa_cache.errors import UserError
from thinkjepa_cache.jsonio import json_safe

FORMAT = "thinkjepa-checkpoint"
VERSION = 1


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save(run: Path, name: str, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None, meta: dict) -> None:
    run.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    optim_meta = None
    if optimizer is not None:
        sd = optimizer.state_dict()
        for pid, state in sd["state"].items():
            for k, v in state.items():
                tensors[f"optim.{pid}.{k}"] = torch.as_tensor(v).detach().cpu().contiguous()
        optim_meta = sd["param_groups"]
    tensors["rng.torch"] = torch.get_rng_state()
    weights = run / f"{name}.safetensors"
    tmp = weights.with_suffix(".safetensors.tmp")
    save_file(tensors, str(tmp))
    os.replace(tmp, weights)
    doc = {"format": FORMAT, "version": VERSION, **meta, "optimizer_groups": optim_meta, "weights_sha256": _sha256(weights)}
    tmpj = run / f"{name}.json.tmp"
    tmpj.write_text(json.dumps(json_safe(doc), indent=1, default=str, allow_nan=False) + "\n")
    os.replace(tmpj, run / f"{name}.json")


def load_meta(run: Path, name: str) -> dict:
    path = run / f"{name}.json"
    if not path.is_file():
        raise UserError(f"{run}: no checkpoint '{name}' (expected {path}); train one with `thinkjepa-train fit`")
    doc = json.loads(path.read_text())
    if doc.get("format") != FORMAT:
        raise UserError(f"{path}: not a thinkjepa checkpoint")
    if doc.get("version", 0) > VERSION:
        raise UserError(f"{path}: checkpoint version {doc.get('version')} is newer than this thinkjepa supports; upgrade")
    return doc


def load(run: Path, name: str, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None = None,
         restore_rng: bool = False) -> dict:
    """Load weights (and optimizer state and RNG) into the given objects; returns the JSON metadata."""
    doc = load_meta(run, name)
    weights = run / f"{name}.safetensors"
    if not weights.is_file() or _sha256(weights) != doc["weights_sha256"]:
        raise UserError(f"{weights}: missing or does not match {name}.json (an interrupted save?); "
                        "use the other checkpoint or retrain")
    tensors = load_file(str(weights))
    state = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise UserError(f"{weights}: weights do not fit this model (missing {missing[:3]}, unexpected {unexpected[:3]})")
    if optimizer is not None:
        groups = doc["optimizer_groups"]
        st: dict = {}
        for k, v in tensors.items():
            if k.startswith("optim."):
                _, pid, key = k.split(".", 2)
                st.setdefault(int(pid), {})[key] = v
        optimizer.load_state_dict({"state": st, "param_groups": groups})
    if restore_rng:
        torch.set_rng_state(tensors["rng.torch"])
    return doc
