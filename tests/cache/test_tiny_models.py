"""The tiny V-JEPA's patch filters are smooth, so its latents move smoothly with an object (what lets a
predictor learn the pusher's dynamics, docs/planning.md), and a tiny-models folder of another recipe is
made again rather than reused."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from thinkjepa_cache.encoders import tiny
from thinkjepa_cache.formats.preprocess import vjepa_pixels

pytestmark = pytest.mark.unit


def _model(smooth: bool):
    return tiny.tiny_vjepa(tiny.PATCH_FILTER_SIGMA if smooth else 0.0).eval()


def _neighbour_correlation(w: torch.Tensor) -> float:
    """Mean correlation of each filter's weights with the weights one pixel to the right."""
    a, b = w[..., :, :-1].reshape(len(w), -1), w[..., :, 1:].reshape(len(w), -1)
    a, b = a - a.mean(1, keepdim=True), b - b.mean(1, keepdim=True)
    return float(((a * b).sum(1) / (a.norm(dim=1) * b.norm(dim=1))).mean())


def test_smoothing_keeps_the_filters_random_and_their_scale_but_makes_them_smooth():
    raw, smooth = _model(False), _model(True)
    w0 = raw.encoder.embeddings.patch_embeddings.proj.weight.detach()  # [D, 3, tubelet, p, p]
    w1 = smooth.encoder.embeddings.patch_embeddings.proj.weight.detach()
    assert w1.shape == w0.shape
    assert torch.isclose(w1.std(), w0.std(), rtol=1e-4)
    assert abs(_neighbour_correlation(w0)) < 0.1  # i.i.d. pixel weights
    assert _neighbour_correlation(w1) > 0.8  # each weight close to its neighbour's
    # the rest of the model is untouched
    for (name, p0), (_, p1) in zip(raw.named_parameters(), smooth.named_parameters()):
        if "patch_embeddings.proj.weight" not in name:
            assert torch.equal(p0, p1), name


def _disk_frames(x: float) -> torch.Tensor:
    """16 identical 64x64 frames: a blue disk of radius 3 px centred at (x, 24) on a grey table."""
    yy, xx = np.mgrid[0:64, 0:64]
    img = np.full((64, 64, 3), 200, np.uint8)
    img[(xx - x) ** 2 + (yy - 24) ** 2 <= 9] = (25, 75, 230)
    return torch.from_numpy(np.repeat(img[None, None], 16, 1))  # [1, 16, 64, 64, 3]


@torch.inference_mode()
def _patch_latents(model, xs) -> np.ndarray:
    """The latent of the patch holding the disk (row 1, column 1 of the 4x4 grid), for each disk position."""
    px = vjepa_pixels(torch.cat([_disk_frames(x) for x in xs]), 64)
    z = model(pixel_values_videos=px, skip_predictor=True).last_hidden_state  # [N, 8 * 16, 96]
    return z.reshape(len(xs), 8, 16, -1)[:, 0, 5].numpy()  # [N, 96]


def test_a_patch_latent_moves_smoothly_with_an_object_inside_it():
    """Moving the disk one pixel at a time across its patch: with smooth filters consecutive latents are close
    against the whole path's spread (the latent is a smooth function of position, which a predictor can
    learn); with i.i.d. pixel weights each pixel's step jumps a large part of the way."""
    xs = list(range(18, 31))

    def roughness(model) -> float:
        z = _patch_latents(model, xs)
        step = np.linalg.norm(np.diff(z, axis=0), axis=1).mean()
        spread = np.linalg.norm(z - z.mean(0), axis=1).mean()
        return float(step / spread)

    smooth, raw = roughness(_model(True)), roughness(_model(False))
    assert smooth < 0.6 * raw, (smooth, raw)


def test_a_folder_made_by_another_recipe_is_made_again(tmp_path, monkeypatch):
    made = []

    class Fake:
        def __init__(self, cfg):
            pass

        def save_pretrained(self, path):
            made.append(path.name)
            path.mkdir(parents=True)

    monkeypatch.setattr("transformers.Qwen3VLForConditionalGeneration", Fake)
    monkeypatch.setattr(tiny, "tiny_vjepa", lambda: Fake(None))
    monkeypatch.setattr(tiny, "build_tokenizer", lambda out: type("T", (), {"get_vocab": lambda self: {
        k: i for i, k in enumerate(tiny.SPECIAL_TOKENS)}})())
    monkeypatch.setattr(tiny, "tiny_qwen_config", lambda vocab: None)
    root = tmp_path / "tiny"
    tiny.make_tiny_models(root)
    assert json.loads((root / "READY.json").read_text())["recipe"] == tiny.TINY_RECIPE
    tiny.make_tiny_models(root)
    assert len(made) == 2  # the second call reused the folder
    (root / "READY.json").write_text(json.dumps({"thinkjepa": "0.1.0", "vjepa": "vjepa2-tiny", "vlm": "qwen3vl-tiny"}))
    tiny.make_tiny_models(root)  # the first recipe's folder (no "recipe"): made again
    assert len(made) == 4
    (root / "READY.json").write_text("{not json")  # a marker that is not ours to read: made again, no traceback
    tiny.make_tiny_models(root)
    assert len(made) == 6
    assert json.loads((root / "READY.json").read_text())["recipe"] == tiny.TINY_RECIPE
