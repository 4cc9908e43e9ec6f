"""Stage-two throughput: store-fed training divided by the same loop fed from in-memory tensors (goal
>= 0.9), train steps/s of the paper predictor config (384/12/6 on 16+16 steps x 256 patches x 1024),
and the step time of each attention form (causal by key prefixes, the dense-mask reference, full) at
the paper predictor on 8+8 steps x 256 patches, alternating rounds, median: the ratio is measured in
one run.

The store is synthetic but in the real format (thinkjepa_train.data.synthetic), with V-JEPA L-size latents
and Qwen3-VL 2B-width states, so reading and decoding it costs what a real store costs per sample.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch


def train_steps(model, opt, batches, cfg, device=torch.device("cpu")) -> float:
    """Samples/s of one pass of the trainer's own optimiser step (thinkjepa_train.training.fit.train_step:
    forward, loss, finiteness check, backward, clipping, step) over `batches`."""
    from thinkjepa_train.training.fit import train_step

    t0 = time.perf_counter()
    n = 0
    for batch in batches:
        train_step(model, opt, batch, cfg, device)
        n += len(batch["index"])
    if device.type == "cuda":
        torch.cuda.synchronize()
    return n / (time.perf_counter() - t0)


def measure(samples: int = 48, workers: int = 1, rounds: int = 3, paper_steps: int = 1, device: str = "cpu") -> dict:
    from thinkjepa_train.training.compute import to_device

    from thinkjepa_train.config.settings import TrainConfig
    from thinkjepa_train.data.samples import StoreData, make_loader
    from thinkjepa_train.data.synthetic import write_synthetic_store
    from thinkjepa_train.training.fit import build_model, make_optimizer

    with tempfile.TemporaryDirectory() as tmp:
        store = write_synthetic_store(Path(tmp) / "bench.zarr", n=samples, past_steps=4, future_steps=4, grid=8,
                                      dim=1024, vlm_dim=2048, layers=(0, 4, 8, 12, 16, 20, 24, 27), enc_tokens=256,
                                      ar_tokens=16)
        dev = torch.device(device)
        cfg = TrainConfig(store=str(store), dim=384, depth=12, heads=6, batch_size=8, workers=workers, device=device)
        data = StoreData(cfg)
        ds = data.dataset("train")
        loader, sampler = make_loader(ds, cfg, shuffle=True)
        memory = [to_device(b, dev) for b in loader]  # the same batches, held in (device) memory
        model = build_model(cfg, data.layout, data.task, dev)
        opt = make_optimizer(model, cfg)
        train_steps(model, opt, memory[:1], cfg, dev)  # warm-up
        fed_runs, mem_runs = [], []
        for r in range(rounds):  # alternate, so drift on a shared machine hits both alike
            sampler.set_epoch(1 + r)
            fed_runs.append(train_steps(model, opt, loader, cfg, dev))
            mem_runs.append(train_steps(model, opt, memory, cfg, dev))
        fed, mem = sorted(fed_runs)[len(fed_runs) // 2], sorted(mem_runs)[len(mem_runs) // 2]
        result = {"store_fed_samples_per_s": fed, "in_memory_samples_per_s": mem, "ratio": fed / mem,
                  "train_samples": len(ds), "workers": workers, "rounds": rounds}

        paper = TrainConfig(dim=384, depth=12, heads=6)
        from thinkjepa_train.config.layout import Layout
        from thinkjepa_train.world.model import WorldModel

        lay = Layout(16, 16, 16, 256, (16, 16), 1024, 2, (0, 4, 8, 12, 16, 20, 24, 27), 2048, 1536, 16)
        torch.manual_seed(0)
        model = WorldModel(paper, lay, "contact").to(dev)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        b = {"index": torch.arange(1), "past": torch.randn(1, 16, 256, 1024), "future": torch.randn(1, 16, 256, 1024),
             "enc_mean": torch.randn(1, 8, 2048), "ar_mean": torch.randn(1, 8, 2048), "contact": torch.ones(1)}
        if paper_steps < 1:
            return result
        train_steps(model, opt, [b], paper, dev)  # warm-up
        t0 = time.perf_counter()
        train_steps(model, opt, [b] * paper_steps, paper, dev)
        dt = (time.perf_counter() - t0) / paper_steps
        result.update(paper_steps_per_s=1 / dt, paper_params=sum(p.numel() for p in model.parameters()),
                      threads=torch.get_num_threads())
    return result


def attention_step_times(batch: int, rounds: int = 5, device: str = "cpu", forms=None) -> dict[str, float]:
    """Median seconds per training step (forward, backward, clipping, AdamW) of the paper predictor
    (384/12/6, film over 2 streams x 8 layers, 8+8 steps x 256 patches = 4096 tokens) per form, a form
    being (attention, precision, FlexAttention on CUDA or key prefixes); one model, the form switched
    between alternating rounds so drift hits every form alike. "causal-mask/fp32" is the step before
    issue 24 (the dense mask, float32): the baseline of every ratio."""
    from thinkjepa_train.config.settings import TrainConfig
    from thinkjepa_train.config.layout import Layout
    from thinkjepa_train.world.model import WorldModel
    from thinkjepa_train.training.fit import make_optimizer, train_step

    dev = torch.device(device)
    cfg = TrainConfig(dim=384, depth=12, heads=6)
    lay = Layout(8, 8, 8, 256, (16, 16), 1024, 2, (0, 4, 8, 12, 16, 20, 24, 27), 2048, 1536, 16)
    torch.manual_seed(0)
    model = WorldModel(cfg, lay, "contact").to(dev)
    opt = make_optimizer(model, cfg)
    b = {"index": torch.arange(batch), "past": torch.randn(batch, 8, 256, 1024), "future": torch.randn(batch, 8, 256, 1024),
         "enc_mean": torch.randn(batch, 8, 2048), "ar_mean": torch.randn(batch, 8, 2048), "contact": torch.ones(batch)}
    forms = forms or ("causal-mask/fp32", "causal/fp32", "full/fp32", "causal/bf16")
    times: dict[str, list[float]] = {f: [] for f in forms}
    for r in range(rounds + 1):  # round 0 warms up
        for form in forms:
            attention, prec, *how = form.split("/")
            model.predictor.attention = attention
            for blk in model.predictor.blocks:
                blk.attn.flex = False if how == ["prefix"] else None
            t0 = time.perf_counter()
            train_step(model, opt, b, TrainConfig(dim=384, depth=12, heads=6, precision=prec), dev)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            if r:
                times[form].append(time.perf_counter() - t0)
    return {f: sorted(v)[len(v) // 2] for f, v in times.items()}


def compile_step_times(batch: int = 1, rounds: int = 3, device: str = "cpu") -> dict[str, float]:
    """Median seconds per step of the paper predictor eager and under --compile (torch.compile of the
    predictor), causal attention, float32, and the first compiled step (compilation included)."""
    from thinkjepa_train.config.settings import TrainConfig
    from thinkjepa_train.config.layout import Layout
    from thinkjepa_train.training.fit import build_model, make_optimizer, train_step

    dev = torch.device(device)
    lay = Layout(8, 8, 8, 256, (16, 16), 1024, 2, (0, 4, 8, 12, 16, 20, 24, 27), 2048, 1536, 16)
    b = {"index": torch.arange(batch), "past": torch.randn(batch, 8, 256, 1024), "future": torch.randn(batch, 8, 256, 1024),
         "enc_mean": torch.randn(batch, 8, 2048), "ar_mean": torch.randn(batch, 8, 2048), "contact": torch.ones(batch)}
    out = {}
    for comp in (False, True):
        cfg = TrainConfig(dim=384, depth=12, heads=6, compile=comp)
        model = build_model(cfg, lay, "contact", dev)
        opt = make_optimizer(model, cfg)
        t0 = time.perf_counter()
        train_step(model, opt, b, cfg, dev)
        first = time.perf_counter() - t0
        ts = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            train_step(model, opt, b, cfg, dev)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            ts.append(time.perf_counter() - t0)
        out["compiled" if comp else "eager"] = sorted(ts)[len(ts) // 2]
        if comp:
            out["first_compiled_step"] = first
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=48)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3, help="alternating store-fed / in-memory passes (median)")
    ap.add_argument("--paper-steps", type=int, default=1)
    ap.add_argument("--attention-batches", default="1", help="batch sizes of the attention comparison ('' skips it)")
    ap.add_argument("--attention-rounds", type=int, default=5)
    ap.add_argument("--compile", action="store_true", help="also time --compile against eager (minutes on CPU)")
    a = ap.parse_args()
    m = measure(a.samples, a.workers, a.rounds, a.paper_steps)
    print(f"store-fed {m['store_fed_samples_per_s']:.2f} samples/s, in-memory {m['in_memory_samples_per_s']:.2f} "
          f"samples/s, median of {a.rounds} ({m['train_samples']} samples, {a.workers} loader worker(s), "
          "4+4 steps x 64 patches x 1024, VLM 8 x 256 x 2048)")
    print(f"store-fed / in-memory = {m['ratio']:.3f}  (goal >= 0.9)")
    print(f"paper predictor config (384/12/6, film, 8192 tokens, batch 1): {m['paper_steps_per_s']:.3f} train steps/s "
          f"on {m['threads']} CPU threads ({m['paper_params'] / 1e6:.1f}M parameters)")
    from thinkjepa_train.training.compute import precision
    from thinkjepa_train.config.settings import TrainConfig

    default = "causal/" + precision(TrainConfig(), torch.device("cpu"), width=384)
    for batch in [int(x) for x in a.attention_batches.split(",") if x]:
        t = attention_step_times(batch, a.attention_rounds)
        base = t["causal-mask/fp32"]
        print(f"training step, paper predictor, 4096 tokens, batch {batch}, median of {a.attention_rounds} alternating "
              f"rounds, {torch.get_num_threads()} threads: " + ", ".join(f"{f} {v:.2f} s ({base / v:.2f}x)" for f, v in t.items())
              + f"; ratios against causal-mask/fp32, the step before (the default then); the default now on this CPU "
              f"(--precision auto): {default}, {base / t[default]:.2f}x")
    if a.compile:
        c = compile_step_times()
        print(f"--compile, paper predictor, batch 1, causal fp32: eager {c['eager']:.2f} s, compiled {c['compiled']:.2f} s "
              f"per step = {c['eager'] / c['compiled']:.2f}x; first compiled step {c['first_compiled_step']:.0f} s")


if __name__ == "__main__":
    main()
