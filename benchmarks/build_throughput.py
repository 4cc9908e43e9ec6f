"""Build throughput divided by models-only throughput on the same clips (goal >= 0.9 on this CPU).

Bench-size models of real width (V-JEPA 2 width 1024, Qwen3-VL width 2048; few layers) so that model
compute dominates as it does at paper scale. Models-only = encode_batch on clips already decoded in
memory; the build adds decoding, preprocessing, encoding to the store's dtype and writing. Decode
workers as the build's default picks them (inline on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch


def bench_models(root: Path) -> tuple[Path, Path]:
    from transformers import Qwen3VLForConditionalGeneration, VJEPA2Model

    from thinkjepa_cache.encoders.tiny import build_tokenizer, tiny_qwen_config, tiny_vjepa_config

    vcfg = tiny_vjepa_config()
    vcfg.hidden_size, vcfg.num_attention_heads, vcfg.num_hidden_layers, vcfg.mlp_ratio = 1024, 16, 2, 4.0
    torch.manual_seed(0)
    VJEPA2Model(vcfg).save_pretrained(root / "vjepa")
    tok = build_tokenizer(root / "vlm")
    qcfg = tiny_qwen_config(tok.get_vocab(), hidden=2048, layers=28)
    qcfg.text_config.intermediate_size = 2048
    Qwen3VLForConditionalGeneration(qcfg).save_pretrained(root / "vlm")
    return root / "vjepa", root / "vlm"


def measure(per_scenario: int = 2, keep: Path | None = None, rounds: int = 2, device: str = "cpu") -> dict:
    """Models-only and build clips/s on the same simulated clips; `keep` copies the built store there."""
    from thinkjepa_cache.build.builder import Models, auto_decode_workers, encode_batch, run_build
    from thinkjepa_cache.datasets import resolve_pipeline
    from thinkjepa_cache.build.decode import prepare_sample
    from thinkjepa_cache.encoders.resolve import ModelChoice
    from thinkjepa_cache.datasets.manifest import load_rows
    from thinkjepa_cache.simulate.dataset import SimOptions, simulate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        simulate_dataset(tmp / "sim", SimOptions(per_scenario=per_scenario), workers=2)
        vj, qw = bench_models(tmp / "models")
        pipe = resolve_pipeline("physion-sim")
        pipe.vlm.layers = [0, 4, 8, 12, 16, 20, 24, 27]
        dev = torch.device(device)
        models = Models(ModelChoice(str(vj), str(qw), "dir"), pipe, dev, torch.bfloat16 if dev.type == "cuda" else torch.float32)
        root, rows = load_rows(pipe, tmp / "sim", None)
        bs = min(pipe.vjepa.batch_size, pipe.vlm.batch_size)
        prepared = [prepare_sample(i, r, str(root), pipe) for i, r in enumerate(rows)]
        encode_batch(models, prepared[:bs])  # warm-up
        workers = auto_decode_workers(dev)
        t_models, t_build = [], []
        for r in range(rounds):  # alternate and keep the best of each: a shared machine's drift hits both alike
            t = time.perf_counter()
            for k in range(0, len(prepared), bs):
                encode_batch(models, prepared[k:k + bs])
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t_models.append(time.perf_counter() - t)
            t = time.perf_counter()
            run_build(pipe, rows, root, tmp / "bench.zarr", models, decode_workers=workers, overwrite=True)
            t_build.append(time.perf_counter() - t)
        t_models, t_build = min(t_models), min(t_build)
        if keep is not None:
            import shutil

            shutil.copytree(tmp / "bench.zarr", keep)
    n = len(rows)
    return {"clips": n, "batch": bs, "models_clips_per_s": n / t_models, "build_clips_per_s": n / t_build,
            "ratio": t_models / t_build, "decode_workers": workers, "device": device}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--per-scenario", type=int, default=2)
    a = ap.parse_args()
    m = measure(a.per_scenario)
    print(f"models only: {m['models_clips_per_s']:.2f} clips/s; build: {m['build_clips_per_s']:.2f} clips/s; "
          f"build / models = {m['ratio']:.3f} ({m['clips']} clips, batch {m['batch']}, "
          f"{m['decode_workers']} decode workers, best of 2, CPU)")


if __name__ == "__main__":
    main()
