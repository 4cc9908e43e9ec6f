"""Stage-two data path at paper size: one loader process's samples/s for FiLM over the same loader with
the VLM switched off (goal >= 0.9), the token-reading path a v1 store forced, bytes per sample with and
without tokens, what compressing the bf16 features buys, and an estimate of what one H100 consumes.

The stores are synthetic but in the real format (thinkjepa_train.data.synthetic, from the store schema):
V-JEPA 16+16 steps x 256 patches x 1024, VLM 8 layers x 1536 prefill tokens (+ 15 thinking tokens) x
2048, bf16. Each figure is measured in this one run; rates are the median of alternating passes.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

PAPER = dict(past_steps=16, future_steps=16, grid=16, dim=1024, vlm_dim=2048, layers=(0, 4, 8, 12, 16, 20, 24, 27),
             enc_tokens=1536, ar_tokens=15)


def loader_rate(store: str, rounds: int, **cfg) -> float:
    """Samples/s of one loader process (the DataLoader in the main process) over the train split."""
    from thinkjepa_train.config.settings import TrainConfig
    from thinkjepa_train.data.samples import StoreData, make_loader

    tc = TrainConfig(store=store, batch_size=4, workers=0, dim=384, depth=12, heads=6, **cfg)
    data = StoreData(tc)
    loader, sampler = make_loader(data.dataset("train"), tc, shuffle=True)
    runs = []
    for r in range(rounds):
        sampler.set_epoch(r)
        t0, n = time.perf_counter(), 0
        for batch in loader:
            n += len(batch["index"])
        runs.append(n / (time.perf_counter() - t0))
    return sorted(runs)[len(runs) // 2]


def stored_bytes(store: str, names=None) -> int:
    from thinkjepa_cache.store import Store

    st = Store.open(store)
    return sum(st.stored_bytes(n) for n in (names or st.array_names()))


def h100_estimate() -> dict:
    """Training FLOPs per sample of the paper predictor (384/12/6, FiLM, 8192 tokens) counted from its
    parameters and attention, over an assumed 40% of the H100's 989 TFLOP/s dense bf16 peak."""
    from thinkjepa_train.config.settings import TrainConfig
    from thinkjepa_train.config.layout import Layout
    from thinkjepa_train.world.model import WorldModel

    lay = Layout(16, 16, 16, 256, (16, 16), 1024, 2, PAPER["layers"], 2048, 1536, 15)
    model = WorldModel(TrainConfig(dim=384, depth=12, heads=6), lay, "contact")
    params = sum(p.numel() for p in model.parameters())
    tokens, d, depth = 16 * 256 * 2, 384, 12  # context + predicted tokens per sample
    dense = 6 * params * tokens  # forward + backward, every weight touched once per token
    attention = 3 * depth * 4 * tokens ** 2 * d  # QK^T and AV, forward + backward
    flops = dense + attention
    per_s = 0.4 * 989e12 / flops
    return {"params": params, "flops_per_sample": flops, "h100_samples_per_s": per_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=16, help="samples per store (the train split is 60%%)")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    from thinkjepa_train.data.synthetic import write_synthetic_store

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        full = write_synthetic_store(Path(tmp) / "full.zarr", n=a.samples, shard_samples=4, **PAPER)
        lean = write_synthetic_store(Path(tmp) / "lean.zarr", n=a.samples, shard_samples=4, keep_tokens=False, **PAPER)
        packed = write_synthetic_store(Path(tmp) / "zstd.zarr", n=a.samples, shard_samples=4, keep_tokens=False,
                                       compress_features=True, **PAPER)
        print(f"wrote three {a.samples}-sample paper-size stores in {time.perf_counter() - t0:.0f} s")
        rates: dict[str, list[float]] = {k: [] for k in ("latents", "film", "film-lean", "tokens", "latents-zstd")}
        for _ in range(a.rounds):  # alternate, so drift on a shared machine hits every path alike
            rates["latents"].append(loader_rate(full, 1, conditioning="none"))
            rates["film"].append(loader_rate(full, 1))
            rates["film-lean"].append(loader_rate(lean, 1))
            rates["tokens"].append(loader_rate(full, 1, enc_tokens=1536))  # a cut no cached mean serves: the v1 path
            rates["latents-zstd"].append(loader_rate(packed, 1, conditioning="none"))
        med = {k: sorted(v)[len(v) // 2] for k, v in rates.items()}
        n = a.samples
        feats = ["vjepa/past", "vjepa/future"]
        b_full, b_lean = stored_bytes(full) / n, stored_bytes(lean) / n
        b_raw, b_zstd = stored_bytes(lean, feats) / n, stored_bytes(packed, feats) / n
        tokens = ["vlm/enc", "vlm/ar"]
        b_tok = stored_bytes(full, tokens) / n
        from thinkjepa_cache.store import Store

        raw_tok = sum(int(np.prod(Store.open(full).shape(t)[1:])) * 2 for t in tokens)
    est = h100_estimate()
    print(f"one loader process, median of {a.rounds} passes, torch {torch.__version__}, {torch.get_num_threads()} threads:")
    print(f"  latents only (--conditioning none):   {med['latents']:.2f} samples/s")
    print(f"  film, cached means (store v2):        {med['film']:.2f} samples/s")
    print(f"  film, store without tokens:           {med['film-lean']:.2f} samples/s")
    print(f"  film reading tokens (the v1 path):    {med['tokens']:.2f} samples/s")
    print(f"  latents only, zstd-compressed:        {med['latents-zstd']:.2f} samples/s")
    print(f"film / latents-only = {med['film'] / med['latents']:.3f}  (goal >= 0.9; the v1 path: "
          f"{med['tokens'] / med['latents']:.3f})")
    print(f"bytes per sample: {b_full / 1e6:.1f} MB with tokens, {b_lean / 1e6:.1f} MB without "
          f"({b_lean / b_full:.3f} of it)")
    print(f"VLM tokens per sample (zstd, padded to S_max): {b_tok / 1e6:.1f} MB stored of {raw_tok / 1e6:.1f} MB raw "
          f"(ratio {raw_tok / b_tok:.2f})")
    print(f"V-JEPA latents per sample: {b_raw / 1e6:.2f} MB raw, {b_zstd / 1e6:.2f} MB with zstd "
          f"(ratio {b_raw / b_zstd:.2f}); read rate zstd / raw = {med['latents-zstd'] / med['latents']:.2f}")
    print(f"H100 estimate: paper predictor {est['params'] / 1e6:.1f}M parameters, {est['flops_per_sample'] / 1e12:.1f} "
          f"TFLOP per training sample -> about {est['h100_samples_per_s']:.0f} samples/s at 40% of 989 TFLOP/s; "
          f"loader processes to feed it at the film rate above: {est['h100_samples_per_s'] / med['film']:.1f}")


if __name__ == "__main__":
    main()
