"""A release checkpoint (`ckpt_best.pt` / `ckpt_latest.pt` of the official ThinkJEPA trainer) as a
thinkjepa run folder: the release's `predictor` and `cls_model` weights under our names, the sizes read
from the weight shapes, the layout from a store (REFERENCE 4b lists the keys; docs/release.md the steps).

Nothing is written unless every parameter of the model finds exactly one release tensor of its shape.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import torch

from thinkjepa_cache.infra.errors import UserError, plain
from thinkjepa_cache.infra.jsonio import atomic_write, json_safe
from thinkjepa_cache.store import Store

from ..config.settings import TrainConfig, check_values
from ..data.samples import StoreData
from ..training import checkpoint
from ..training.checkpoint import sha256_file
from ..training.run_folder import Progress, RunFolder
from ..world.model import WorldModel, check_registered
from .args import options_from_args

PROFILES = ("release-v1", "release-v2")

# Names the release renamed; its loader maps them on load, and so do we.
LEGACY_PREFIXES = {
    "predictor_embed.": "context_adapter.", "mask_tokens.": "query_templates.", "predictor_blocks.": "rollout_layers.",
    "predictor_norm.": "rollout_norm.", "predictor_proj.": "output_adapter.", "vlm_old_proj.": "guidance_old_adapter.",
    "vlm_new_proj.": "guidance_new_adapter.", "vlm_adapters.": "guidance_fusion_mlps.", "vlm_gate.": "guidance_layer_scale.",
}

# release predictor key prefix -> ours (within WorldModel); block keys are mapped per layer below
PREDICTOR_NAMES = {
    "context_adapter.": "predictor.in_proj.", "rollout_norm.": "predictor.norm.", "output_adapter.": "predictor.out_proj.",
    "guidance_old_adapter.": "conditioner.sig.enc_proj.", "guidance_new_adapter.": "conditioner.sig.ar_proj.",
    "guidance_fusion_mlps.": "conditioner.mlps.",
}
BLOCK_NAMES = {"norm1.": "norm1.", "norm2.": "norm2.", "attn.qkv.": "attn.qkv.", "attn.proj.": "attn.proj.",
               "mlp.fc1.": "mlp.0.", "mlp.fc2.": "mlp.3."}
UNUSED = {"query_templates.0"}  # the release builds two mask tokens and uses the second


def read_release_checkpoint(path: Path) -> dict:
    """The checkpoint dict, loaded without running pickled code (weights_only=True)."""
    if not path.is_file():
        raise UserError(f"{path}: no such checkpoint file")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04" and magic[:1] != b"\x80":  # torch.save writes a zip archive (or, legacy, a pickle)
        raise UserError(f"{path}: not a torch checkpoint (neither the zip archive torch.save writes nor a pickle)")
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = plain(str(e)).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"{path}: refused: loading it needs pickled code, not only tensors ({first[:160]}); "
                        "only checkpoints that torch.load(weights_only=True) reads are imported") from None
    except Exception as e:  # noqa: BLE001  (torch's unpickler raises KeyError, IndexError... on bytes that are not a checkpoint)
        raise UserError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {str(e)[:160]})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("predictor"), dict) or not isinstance(doc.get("cls_model"), dict):
        have = sorted(doc)[:8] if isinstance(doc, dict) else type(doc).__name__
        raise UserError(f"{path}: not a release checkpoint: it needs the 'predictor' and 'cls_model' state dicts "
                        f"(has {have})")
    return doc


def modern_names(state: dict) -> dict:
    """The release's own renaming of older keys (predictor_blocks. -> rollout_layers., ...)."""
    out = {}
    for k, v in state.items():
        for old, new in LEGACY_PREFIXES.items():
            if k.startswith(old):
                k = new + k[len(old):]
                break
        out[k] = v
    return out


def our_name(key: str) -> str | None:
    """Our WorldModel parameter for a release predictor key, None for a key we do not map."""
    if key == "query_templates.1":
        return "predictor.mask_token"
    if key == "guidance_layer_scale":
        return "conditioner.gates"
    if key.startswith("rollout_layers."):
        _, i, rest = key.split(".", 2)
        for old, new in BLOCK_NAMES.items():
            if rest.startswith(old):
                return f"predictor.blocks.{i}.{new}{rest[len(old):]}"
        return None
    for old, new in PREDICTOR_NAMES.items():
        if key.startswith(old):
            return new + key[len(old):]
    return None


def mapped_state(doc: dict) -> tuple[dict[str, torch.Tensor], list[str]]:
    """(our name -> tensor, release keys we do not know)."""
    state, unknown = {}, []
    for k, v in modern_names(doc["predictor"]).items():
        name = our_name(k)
        if name is None:
            if k not in UNUSED:
                unknown.append(f"predictor.{k}")
            continue
        state[name] = v.reshape(v.shape[0], -1) if name == "conditioner.gates" else v  # [depth, 1, 1] -> [depth, 1]
    for k, v in doc["cls_model"].items():
        state[f"head.{k}"] = v
    return state, unknown


def sizes_from_weights(state: dict[str, torch.Tensor]) -> dict:
    """The predictor's sizes as the weight shapes give them (the release's args leave the VLM dims at 0)."""
    need = ["predictor.in_proj.weight", "predictor.blocks.0.mlp.0.weight"]
    missing = [k for k in need if k not in state]
    if missing:
        raise UserError(f"release checkpoint: no {missing[0]} (the release's "
                        f"{'context_adapter' if 'in_proj' in missing[0] else 'rollout_layers.0.mlp.fc1'} weight)")
    width = state["predictor.in_proj.weight"].shape[0]
    depth = 1 + max(int(k.split(".")[2]) for k in state if k.startswith("predictor.blocks."))
    sizes = {"dim": width, "depth": depth, "mlp_ratio": state["predictor.blocks.0.mlp.0.weight"].shape[0] / width}
    if "conditioner.mlps.0.1.weight" in state:
        sizes["cond_hidden"] = state["conditioner.mlps.0.1.weight"].shape[0]
    return sizes


def check_profile(profile: str) -> None:
    if profile not in PROFILES:
        raise UserError(f"--profile must be {' or '.join(PROFILES)}, got {profile!r}")


def import_config(doc: dict, state: dict, profile: str, store: str, heads: int = 6, overrides: dict | None = None,
                  ignore_args: set[str] = frozenset(), without_args: bool = False) -> TrainConfig:
    """The run config of an imported checkpoint: the profile, then the sizes its weight shapes give, then
    every option its own `args` determine (release_args), then `overrides` (the --set flags)."""
    check_profile(profile)
    values = TrainConfig.from_file(profile)
    values.update(sizes_from_weights(state))
    if heads < 1:
        raise UserError(f"--heads must be >= 1 (the release uses 6), got {heads}")
    values.update({"heads": heads, "store": store, "device": "cpu"})
    args = doc.get("args")
    if not isinstance(args, dict):
        if not without_args:
            raise UserError("release checkpoint: it holds no 'args' (its trainer's options), so what it was trained with "
                            "cannot be checked against the profile (docs/release.md); pass --without-args to import it "
                            f"with the {profile} profile's options as they are")
        if ignore_args:
            raise UserError(f"--ignore-arg {sorted(ignore_args)[0]}: the checkpoint holds no args to ignore")
    else:
        values.update(check_values(options_from_args(args, profile, Store.open(store).header, ignore_args),
                                   "the checkpoint's args"))
    values.update(check_values(overrides or {}, "import-release --set"))
    return check_registered(TrainConfig(**values).validate())


def import_checkpoint(source: Path, out: Path, profile: str, store: str, heads: int = 6, overrides: dict | None = None,
                      ignore_args: set[str] = frozenset(), echo=print, without_args: bool = False) -> Path:
    """Write run folder `out` from release checkpoint `source` for a model of `profile` over `store`."""

    check_profile(profile)  # before the file is read: a wrong flag is named first
    if RunFolder(out).holds_run():
        raise UserError(f"{out} already holds a run; choose another --out")
    doc = read_release_checkpoint(source)
    state, unknown = mapped_state(doc)
    cfg = import_config(doc, state, profile, store, heads, overrides, ignore_args, without_args)
    data = StoreData(cfg)
    model = WorldModel(cfg, data.layout, data.task)
    ours = model.state_dict()
    missing = sorted(set(ours) - set(state))
    extra = sorted(unknown + [k for k in state if k not in ours])
    shaped = [f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in ours.items() if k in state and state[k].shape != v.shape]
    if missing or extra or shaped:
        parts = [f"missing {missing[:4]}{' ...' if len(missing) > 4 else ''}" if missing else "",
                 f"unexpected {extra[:4]}{' ...' if len(extra) > 4 else ''}" if extra else "",
                 f"mis-shaped {shaped[:3]}" if shaped else ""]
        raise UserError(f"{source}: does not fit the {profile} model over {store} (our names): "
                        + "; ".join(p for p in parts if p) + "; nothing written")
    model.load_state_dict({k: state[k].to(v.dtype) for k, v in ours.items()}, strict=True)
    out.mkdir(parents=True, exist_ok=True)
    args = doc.get("args") if isinstance(doc.get("args"), dict) else {}
    record = {"source": str(source.resolve()), "sha256": sha256_file(source), "profile": profile,
              "epoch": doc.get("epoch"), "best": doc.get("best"), "target_epochs": doc.get("target_epochs"), "args": args}
    atomic_write(out / "release-import.json", json.dumps(json_safe(record), indent=1, default=str) + "\n")
    RunFolder(out).write_config(cfg.to_dict(), data.layout.to_dict(), data.task.name, model.dims)
    epoch = int(doc["epoch"]) + 1 if isinstance(doc.get("epoch"), int) else cfg.epochs
    progress = Progress(epoch=epoch)
    meta = {"config": cfg.to_dict(), "task": data.task.name, "layout": data.layout.to_dict(), "world_size": 1,
            **progress.to_meta(), "store": data.fingerprint, "imported_from": record["sha256"]}
    for name in ("best", "last"):
        checkpoint.save(out, name, model, None, meta)
    echo(f"imported {len(state)} tensors from {source} ({profile}, sizes {cfg.dim}/{cfg.depth}/{heads}) "
         f"-> {out}")
    return out
