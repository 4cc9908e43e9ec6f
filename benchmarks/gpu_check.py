"""GPU check for a lent CUDA machine (under 10 minutes): a short build and training on the GPU, and
the same ratios as on CPU: build / models alone (bf16), store-fed / in-memory training, paper-config
train steps/s; the training step per attention path (FlexAttention's block mask, key prefixes, the
dense mask, full) and precision, and --compile against eager; planning on the GPU (a small pusher run:
search time against candidates x horizon, batched rollout against the training step); then the `-m gpu`
tests.
Run: .venv/bin/python benchmarks/gpu_check.py
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))


def main() -> None:
    if not torch.cuda.is_available():
        sys.exit("no CUDA device: this script is for a GPU machine")
    import build_throughput
    import planning
    import train_throughput

    t0 = time.perf_counter()
    print(f"device: {torch.cuda.get_device_name(0)}, torch {torch.__version__}")
    b = build_throughput.measure(per_scenario=2, device="cuda")
    print(f"build / models alone (bf16, bench models): {b['build_clips_per_s']:.2f} / {b['models_clips_per_s']:.2f} "
          f"clips/s = {b['ratio']:.3f} ({b['decode_workers']} decode workers)")
    t = train_throughput.measure(samples=48, workers=2, rounds=3, paper_steps=5, device="cuda")
    print(f"training store-fed / in-memory (384/12/6, bf16 autocast): {t['store_fed_samples_per_s']:.1f} / "
          f"{t['in_memory_samples_per_s']:.1f} samples/s = {t['ratio']:.3f}")
    print(f"paper predictor config: {t['paper_steps_per_s']:.2f} train steps/s (batch 1, 8192 tokens)")
    forms = ("causal-mask/fp32", "causal-mask/bf16", "causal/bf16/prefix", "causal/bf16", "full/bf16", "causal/fp16")
    a = train_throughput.attention_step_times(4, rounds=5, device="cuda", forms=forms)
    base = a["causal-mask/bf16"]
    print("training step, paper predictor, 4096 tokens, batch 4: " + ", ".join(f"{f} {v * 1e3:.1f} ms ({base / v:.2f}x)"
                                                                               for f, v in a.items())
          + "; ratios against causal-mask/bf16 (causal/bf16 = FlexAttention's block mask)")
    c = train_throughput.compile_step_times(batch=4, rounds=5, device="cuda")
    print(f"--compile (causal, --precision auto = bf16 on CUDA, batch 4): eager {c['eager'] * 1e3:.1f} ms, compiled "
          f"{c['compiled'] * 1e3:.1f} ms = {c['eager'] / c['compiled']:.2f}x; first compiled step {c['first_compiled_step']:.0f} s")
    with tempfile.TemporaryDirectory(prefix="thinkjepa-gpu-plan-") as tmp:
        p = planning.measure(planning.make_demo_run(Path(tmp), "cuda"), "tiny", "cuda")
    print(f"planning on cuda: encode {p['encode_s']:.3f} s per control step, batched rollout / training step rate "
          f"{p['rollout_over_train']:.2f}")
    rc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", "gpu", "tests/test_gpu.py"]).returncode
    print(f"gpu tests: exit {rc}; total {time.perf_counter() - t0:.0f} s")
    sys.exit(rc)


if __name__ == "__main__":
    main()
