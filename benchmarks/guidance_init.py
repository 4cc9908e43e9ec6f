"""Which guidance parameterisation opens at the default settings: the measurement behind the default.

Builds the cue dataset (thinkjepa_cache.datasets.cue: the label is visible only in frames the VLM
samples) with the tiny models, trains each variant for the default length (20 epochs, lr 1e-4,
warmup + cosine) and prints, per variant, held-out accuracy and AUC with the run's own VLM features,
the AUC with the VLM features permuted across samples, and the last block's guidance ratio
(||guidance change|| / ||activation||). The figure printed last is AUC(film, default) / AUC(none).
CPU only; about 30 s per variant and seed on 2 cores.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

VARIANTS = {  # name -> fit options
    "none": dict(conditioning="none"),
    "vlm-only (V-JEPA input zeroed)": dict(model="vlm-only"),
    "vlm-mlp": dict(model="vlm-mlp"),
    "film zero (default)": dict(conditioning="film"),
    "film tanh-gate": dict(conditioning="film", guidance_init="tanh-gate"),
    "film tanh-gate + guidance lr 1e-3": dict(conditioning="film", guidance_init="tanh-gate", guidance_lr=1e-3),
    "film zero + guidance lr 1e-3": dict(conditioning="film", guidance_lr=1e-3),
    "adaln (default)": dict(conditioning="adaln"),
    "xattn zero (default)": dict(conditioning="xattn"),
    "xattn tanh-gate": dict(conditioning="xattn", guidance_init="tanh-gate"),
    "xattn zero + guidance lr 1e-3": dict(conditioning="xattn", guidance_lr=1e-3),
}


def build_cue_store(tmp: Path, trials: int) -> Path:
    import torch

    from thinkjepa_cache.build.builder import Models, run_build
    from thinkjepa_cache.datasets import resolve_pipeline
    from thinkjepa_cache.encoders.resolve import resolve_models
    from thinkjepa_cache.datasets.manifest import load_rows
    from thinkjepa_cache.datasets.cue import write_cue_dataset

    pipe = resolve_pipeline("physion-sim")
    write_cue_dataset(tmp / "data", pipe.sampling, trials=trials)
    models = Models(resolve_models(pipe, "tiny"), pipe, torch.device("cpu"), torch.float32)
    run_build(pipe, load_rows(pipe, tmp / "data", None)[1], tmp / "data", tmp / "cue.zarr", models, decode_workers=0)
    return tmp / "cue.zarr"


def run_variant(store: Path, out: Path, seed: int, **options) -> dict:
    import torch

    from thinkjepa_train.config.settings import TrainConfig
    from thinkjepa_train.training.evaluate import evaluate, guidance_gain
    from thinkjepa_train.run.trained import Run
    from thinkjepa_train.training.fit import fit

    cfg = TrainConfig(store=str(store), seed=seed, select="last", **options)
    fit(cfg, out, progress=False, echo=lambda *a: None)
    r = Run.open(out, "last")
    model, data, c = r.model, r.data, r.config
    m = evaluate(model, data, "test", torch.device("cpu"), c).row()
    gain = guidance_gain(model, data, "test", torch.device("cpu"), c, m)
    return {"acc": m["acc"], "auc": m["auc"], "permuted_auc": gain["permuted"] if gain else float("nan"),
            "ratio": m["guidance"][-1]["ratio"] if m.get("guidance") else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=96)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--only", default="", help="comma list of variant names (default: all; see VARIANTS)")
    args = ap.parse_args()
    names = [n for n in VARIANTS if not args.only or n in args.only.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        store = build_cue_store(Path(tmp), args.trials)
        print("| variant | seed | test acc | test AUC | AUC, VLM permuted | last block ratio |")
        print("| --- | --- | --- | --- | --- | --- |")
        auc: dict[str, float] = {}
        for name in names:
            for seed in range(args.seeds):
                r = run_variant(store, Path(tmp) / f"{len(auc)}-{seed}", seed, **VARIANTS[name])
                auc[name] = auc.get(name, 0.0) + r["auc"] / args.seeds
                print(f"| {name} | {seed} | {r['acc']:.3f} | {r['auc']:.3f} | {r['permuted_auc']:.3f} | {r['ratio']:.3g} |",
                      flush=True)
        if "film zero (default)" in auc and "none" in auc:
            print(f"AUC film (default) / AUC none: {auc['film zero (default)'] / auc['none']:.2f}")


if __name__ == "__main__":
    main()
