"""Checkpoints: `<name>.safetensors` (weights, optimizer tensors, RNG) + `<name>.json` (config, step,
metrics, store fingerprint, the weights' sha256). Both are written to temporary files and renamed;
the JSON goes last and names the weights' hash, so a half-written checkpoint is detected on load."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file
from safetensors.torch import save as serialize

from thinkjepa_cache.infra.errors import RuntimeFailure, UserError
from thinkjepa_cache.infra.jsonio import atomic_write, json_safe

FORMAT = "thinkjepa-checkpoint"
VERSION = 1


def sha256_file(path: Path) -> str:
    """The file's sha256, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save(run: Path, name: str, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None, meta: dict) -> None:
    run.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    bad = [k[6:] for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:  # never a checkpoint from a non-finite state: it would resume into NaN and evaluate to noise
        raise RuntimeFailure(f"{run}: not saving checkpoint '{name}': {len(bad)} weight tensor(s) are non-finite "
                             f"({', '.join(bad[:3])}); training diverged: lower --lr or set --clip")
    optim_meta = None
    if optimizer is not None:
        sd = optimizer.state_dict()
        for pid, state in sd["state"].items():
            for k, v in state.items():
                tensors[f"optim.{pid}.{k}"] = torch.as_tensor(v).detach().cpu().contiguous()
        optim_meta = sd["param_groups"]
    tensors["rng.torch"] = torch.get_rng_state()
    weights, prev = run / f"{name}.safetensors", run / f"{name}.prev.safetensors"
    if weights.is_file():  # kept until the new record is written: a kill in between leaves a consistent pair
        os.replace(weights, prev)
    atomic_write(weights, serialize(tensors))
    doc = {"format": FORMAT, "version": VERSION, **meta, "optimizer_groups": optim_meta, "weights_sha256": sha256_file(weights)}
    atomic_write(run / f"{name}.json", json.dumps(json_safe(doc), indent=1, default=str, allow_nan=False) + "\n")
    prev.unlink(missing_ok=True)


def load_meta(run: Path, name: str) -> dict:
    path = run / f"{name}.json"
    if not path.is_file():
        raise UserError(f"{run}: no checkpoint '{name}' (expected {path}); train one with `thinkjepa-train fit`")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:  # truncated by a full disk, or edited
        other = "best" if name == "last" else "last"
        raise UserError(f"{path}: damaged checkpoint record ({e}); use the other one (--checkpoint {other}), or "
                        f"remove {path.name} and its .safetensors and rerun `fit --resume` to redo that epoch") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise UserError(f"{path}: not a thinkjepa checkpoint")
    if doc.get("version", 0) > VERSION:
        raise UserError(f"{path}: checkpoint version {doc.get('version')} is newer than this thinkjepa supports; upgrade")
    return doc


def matching_weights(run: Path, name: str, doc: dict) -> Path | None:
    """The weights file the record names by hash: `<name>.safetensors`, or, when a save was killed after
    writing new weights but before their record, the previous weights it kept (`<name>.prev.safetensors`)."""
    for path in (run / f"{name}.safetensors", run / f"{name}.prev.safetensors"):
        if path.is_file() and sha256_file(path) == doc["weights_sha256"]:
            return path
    return None


def load(run: Path, name: str, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None = None,
         restore_rng: bool = False) -> dict:
    """Load weights (and optimizer state and RNG) into the given objects; returns the JSON metadata."""
    doc = load_meta(run, name)
    weights = matching_weights(run, name, doc)
    if weights is None:
        raise UserError(f"{run / (name + '.safetensors')}: missing or does not match {name}.json; "
                        "use the other checkpoint or retrain")
    tensors = load_file(str(weights))
    state = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:  # never written by save(): a file made or edited elsewhere; it would predict NaN with exit 0
        raise UserError(f"{weights}: {len(bad)} weight tensor(s) are non-finite ({', '.join(bad[:3])}); this checkpoint "
                        "cannot predict anything: use the other one (--checkpoint) or retrain")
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
