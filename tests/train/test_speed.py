"""The training step's speed options, checked for exactness on CPU: FlexAttention's block mask (forward:
torch 2.13 has no CPU backward; CUDA in tests/test_gpu.py), gradient accumulation, precision and
torch.compile. Their timings are benchmarks (benchmarks/train_throughput.py), never tests."""

from __future__ import annotations

import json

import pytest
import torch

from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.data.synthetic import write_synthetic_store
from thinkjepa_train.models.predictor import flex_causal_attention, frame_causal_attention, frame_causal_mask
from thinkjepa_train.training.fit import accumulation_plan, build_model, fit, make_optimizer, train_step

from conftest import run_main
from trainutil import QUIET, SMALL, batch_for, layout

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("steps, per_step, b", [(4, 5, 2), (3, 7, 1), (2, 256, 2), (5, 128, 1)])
def test_flex_block_mask_equals_the_masked_reference(steps, per_step, b):
    """Odd tokens per step (partial 128-blocks), whole 128-blocks, batch > 1."""
    torch.manual_seed(0)
    q, k, v = (torch.randn(b, 2, steps * per_step, 8) for _ in range(3))
    ref = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=frame_causal_mask(steps, per_step))
    out = flex_causal_attention(q, k, v, per_step, compiled=False)
    assert float((out - ref).abs().max()) < 1e-5


def masked_reference(q, k, v, steps, per_step):
    return torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=frame_causal_mask(steps, per_step))


@pytest.mark.parametrize("steps, per_step, b", [(4, 5, 2), (3, 7, 1), (1, 9, 3), (6, 4, 2)])
def test_prefix_flash_attention_equals_the_masked_reference_outputs_and_gradients(steps, per_step, b):
    """The CPU key-prefix path (the flash kernel's forward and backward, gradients accumulated by hand):
    outputs and the gradients of q, k and v equal the dense-mask SDPA's in float64, on strided inputs
    as the predictor passes them ([B, N, H, hd] memory seen as [B, H, N, hd])."""
    torch.manual_seed(0)
    n = steps * per_step
    q, k, v = (torch.randn(b, n, 3, 8, dtype=torch.float64).transpose(1, 2).requires_grad_() for _ in range(3))
    q2, k2, v2 = (t.detach().clone().requires_grad_() for t in (q, k, v))
    out, ref = frame_causal_attention(q, k, v, per_step), masked_reference(q2, k2, v2, steps, per_step)
    assert out.grad_fn.name().startswith("PrefixFlashAttention")
    assert float((out - ref).abs().max()) < 1e-12
    w = torch.randn(out.shape, dtype=torch.float64)
    (out * w).sum().backward()
    (ref * w).sum().backward()
    for a, r in ((q, q2), (k, k2), (v, v2)):
        assert float((a.grad - r.grad).abs().max()) < 1e-12


def test_prefix_flash_attention_passes_gradcheck():
    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 2, 3 * 3, 4, dtype=torch.float64, requires_grad=True) for _ in range(3))
    assert torch.autograd.gradcheck(lambda q, k, v: frame_causal_attention(q, k, v, 3), (q, k, v))


def test_prefix_flash_attention_under_bf16_autocast_runs_in_bf16_like_sdpa():
    """Under CPU autocast it runs in bfloat16 as SDPA would: the output's dtype and values (to bf16
    rounding) are the masked SDPA's under the same autocast, and float32 gradients come back."""
    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 3, 4 * 16, 16, requires_grad=True) for _ in range(3))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, ref = frame_causal_attention(q, k, v, 16), masked_reference(q, k, v, 4, 16)
    assert out.dtype == ref.dtype == torch.bfloat16
    assert float((out.float() - ref.float()).abs().max()) < 2e-2
    out.float().sum().backward()
    assert q.grad.dtype == torch.float32 and torch.isfinite(q.grad).all()


def test_accumulation_plan_weights_by_samples():
    assert accumulation_plan([4, 4, 4, 4, 2], 2) == [(0.5, False), (0.5, True), (0.5, False), (0.5, True), (1.0, True)]
    assert accumulation_plan([8, 8, 3], 3) == [(8 / 19, False), (8 / 19, False), (3 / 19, True)]
    assert accumulation_plan([8, 8], 1) == [(1.0, True), (1.0, True)]


def test_gradient_accumulation_equals_one_big_batch():
    """Two micro-batches of 4 with --grad-accum 2: the weights after the step are those of one batch of 8."""
    lay = layout()
    batch = batch_for(lay, b=3)
    big = {k: torch.cat([v, v.flip(0)] + [v[:2]]) if v.dim() else v for k, v in batch.items()}  # 8 samples
    big["index"] = torch.arange(8)
    halves = [{k: v[:4] for k, v in big.items()}, {k: v[4:] for k, v in big.items()}]
    out = {}
    for accum in (1, 2):
        cfg = TrainConfig(**SMALL, grad_accum=accum, clip=1.0)
        model = build_model(cfg, lay, "trajectory", torch.device("cpu"))
        opt = make_optimizer(model, cfg)
        if accum == 1:
            train_step(model, opt, big, cfg, torch.device("cpu"))
        else:
            for (w, stepped), half in zip(accumulation_plan([4, 4], 2), halves):
                train_step(model, opt, half, cfg, torch.device("cpu"), weight=w, step=stepped)
        out[accum] = {n: p.detach().clone() for n, p in model.named_parameters()}
    for n in out[1]:
        torch.testing.assert_close(out[2][n], out[1][n], atol=2e-6, rtol=1e-5, msg=n)


def test_fit_with_grad_accum_counts_optimiser_steps_and_resumes_bit_for_bit(tmp_path):
    store = write_synthetic_store(tmp_path / "s.zarr", task="trajectory", n=40)
    cfg = TrainConfig(store=str(store), epochs=2, batch_size=4, grad_accum=3, checkpoint_every=1, **SMALL)
    whole = fit(cfg, tmp_path / "whole", **QUIET)
    assert whole.steps == 2 * 2  # 24 train samples: 6 batches of 4 = 2 steps of 3 per epoch
    part = fit(cfg, tmp_path / "part", stop_after=3, **QUIET)
    assert part.steps == 3 and not part.finished
    again = fit(cfg, tmp_path / "part", resume=True, **QUIET)
    assert again.steps == 4
    from safetensors.torch import load_file

    a, b = load_file(str(tmp_path / "whole" / "last.safetensors")), load_file(str(tmp_path / "part" / "last.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a if k.startswith("model."))


def test_precision_options(tmp_path, capsys):
    from thinkjepa_train.cli import main

    store = write_synthetic_store(tmp_path / "s.zarr", n=16)
    code, out, err = run_main(main, ["fit", "--store", store, "--out", tmp_path / "bf16", "--epochs", 1, "--precision", "bf16",
                                     "--dim", 32, "--depth", 2, "--heads", 2, "--no-progress"], capsys)
    assert code == 0, err
    cfg = json.loads((tmp_path / "bf16" / "config.json").read_text())["config"]
    assert cfg["precision"] == "bf16"
    for bad, msg in ((["--precision", "fp16"], "--precision fp16 needs a CUDA device"),
                     (["--precision", "fp8"], "--precision must be auto, fp32, bf16 or fp16"),
                     (["--grad-accum", "0"], "--grad-accum must be at least 1")):
        code, out, err = run_main(main, ["fit", "--store", store, "--out", tmp_path / "x", "--device", "cpu",
                                         "--no-progress", *bad], capsys)
        assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err


def test_auto_precision_is_resolved_by_device_and_width_and_recorded(tmp_path):
    from thinkjepa_train.training.compute import cpu_has_bf16, precision

    cfg = TrainConfig()
    assert precision(cfg, torch.device("cpu"), 64) == "fp32"  # tiny predictors: bf16 measured 2.1x slower
    assert precision(cfg, torch.device("cpu"), 384) == ("bf16" if cpu_has_bf16() else "fp32")
    assert precision(cfg, torch.device("cuda"), 64) == "bf16"
    assert precision(TrainConfig(precision="fp32"), torch.device("cpu"), 384) == "fp32"
    store = write_synthetic_store(tmp_path / "s.zarr", n=16)
    run = fit(TrainConfig(store=str(store), epochs=1, **SMALL), tmp_path / "run", **QUIET).run
    assert json.loads((run / "config.json").read_text())["config"]["precision"] == "fp32"
    meta = json.loads((run / "last.json").read_text())
    assert meta["config"]["precision"] == "fp32"


@pytest.mark.parametrize("backend", ["aot_eager", pytest.param("inductor", marks=pytest.mark.slow)])
def test_compiled_predictor_trains_like_eager(backend, monkeypatch):
    """--compile: torch.compile of the predictor in place (parameter names unchanged), the same losses.
    By default through dynamo and AOT autograd only (`aot_eager`: the same graph capture, forward and
    backward, seconds instead of inductor's minutes of C++ compilation); the product's own backend,
    inductor, in the slow tier."""
    real = torch.nn.Module.compile
    monkeypatch.setattr(torch.nn.Module, "compile", lambda self, **kw: real(self, backend=backend, **kw))
    lay = layout()
    batch = batch_for(lay)
    losses, names = {}, {}
    for comp in (False, True):
        cfg = TrainConfig(**SMALL, compile=comp)
        model = build_model(cfg, lay, "trajectory", torch.device("cpu"))
        opt = make_optimizer(model, cfg)
        losses[comp] = [float(train_step(model, opt, batch, cfg, torch.device("cpu"))[0]) for _ in range(3)]
        names[comp] = list(model.state_dict())
    assert names[True] == names[False]
    assert losses[True] == pytest.approx(losses[False], rel=1e-4)
