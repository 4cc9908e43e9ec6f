"""What every guidance form shares: the layer map (which VLM level each predictor block reads), the
per-layer signature of the streams' means, what a block receives (`BlockGuidance`), and `GuidanceForm`,
the base a form's module subclasses and registers (models/guidance/__init__.py)."""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from torch import nn


def zero_linear(fan_in: int, fan_out: int) -> nn.Linear:
    """A Linear whose weight and bias start at zero: its output is 0 at init, its weight's gradient is not."""
    lin = nn.Linear(fan_in, fan_out)
    nn.init.zeros_(lin.weight)
    nn.init.zeros_(lin.bias)
    return lin


LAYER_MAPS = ("pyramid", "index")


def pyramid_level(block: int, depth: int, levels: int) -> int:
    """VLM level read by predictor block `block`: round(block (L-1) / (depth-1)), halves rounded up."""
    if depth <= 1 or levels <= 1:
        return 0
    return int(math.floor(block * (levels - 1) / (depth - 1) + 0.5))


def block_level(block: int, depth: int, levels: int, layer_map: str = "pyramid") -> int | None:
    """The VLM level block `block` reads, or None (layer_map "index" past the last level)."""
    if layer_map == "index":
        return block if block < levels else None
    return pyramid_level(block, depth, levels)


class Signature(nn.Module):
    """Per-layer means of each stream [B, L, Dc] -> [B, L, S] with S = dim (one stream, signature
    "streams") or 4 dim (two streams, or signature "four")."""

    def __init__(self, vlm_dim: int, dim: int, sources: list[str], adapters: str = "shared", signature: str = "streams"):
        super().__init__()
        self.sources, self.adapters, self.four = list(sources), adapters, signature == "four"
        if adapters == "separate":  # the release's guidance_old_adapter / guidance_new_adapter
            self.enc_proj = nn.Linear(vlm_dim, dim, bias=False)
            self.ar_proj = nn.Linear(vlm_dim, dim, bias=False)
        else:
            self.proj = nn.Linear(vlm_dim, dim, bias=False)
        self.out_dim = dim * (4 if len(self.sources) == 2 or self.four else 1)

    def project(self, stream: str, x: torch.Tensor) -> torch.Tensor:
        return (getattr(self, f"{stream}_proj") if self.adapters == "separate" else self.proj)(x)

    def forward(self, batch: dict) -> torch.Tensor:
        streams = {s: self.project(s, batch[f"{s}_mean"]) for s in self.sources}  # each [B, L, dim]
        if len(streams) == 1 and not self.four:
            return next(iter(streams.values()))
        some = next(iter(streams.values()))
        o, n = streams.get("enc", torch.zeros_like(some)), streams.get("ar", torch.zeros_like(some))
        return torch.cat([o, n, (o - n).abs(), o * n], dim=-1)  # [B, L, 4 dim]

    def at(self, sig: torch.Tensor, level: int | None) -> torch.Tensor:
        """One level's signature [B, S] of sig [B, L, S]; the zero signature for None."""
        return sig.new_zeros(sig.shape[0], sig.shape[2]) if level is None else sig[:, level]


class BlockGuidance:
    """What each predictor block receives, computed once per batch."""

    def __init__(self, kind: str, per_level, depth: int, levels: int, gates: torch.Tensor | None = None,
                 per_block=None, layer_map: str = "pyramid"):
        self.kind, self.per_level, self.depth, self.levels = kind, per_level, depth, levels
        self.gates, self.per_block, self.layer_map = gates, per_block, layer_map

    def for_block(self, i: int) -> dict:
        if self.kind == "film":
            return {"film": self.per_block[i]}
        if self.kind == "adaln":
            return {"ada": self.per_block[i]}
        level = block_level(i, self.depth, self.levels, self.layer_map)
        if level is None:
            return {}
        tokens, mask = self.per_level[level]
        return {"ctx": (tokens, mask, None if self.gates is None else torch.tanh(self.gates[i]))}


class GuidanceForm(nn.Module):
    """A way the VLM's features reach the predictor's blocks. A subclass sets `name`, what it reads from the
    store (`reads`: "means", the per-layer token means, or "tokens"), whether the predictor's blocks need
    cross-attention layers (`cross_attention`), whether the v1 batch mean of per-layer means applies
    (`batch_mean`), and builds itself from a config (`build`); forward(batch) -> BlockGuidance."""

    name: ClassVar[str] = ""
    reads: ClassVar[str] = "means"
    cross_attention: ClassVar[bool] = False
    batch_mean: ClassVar[bool] = True

    @classmethod
    def build(cls, cfg, vlm_dim: int, dim: int, depth: int, hidden: int, levels: int) -> "GuidanceForm":
        raise NotImplementedError
