"""VLM guidance for the predictor: film, adaln, xattn (none = no conditioner).

Every VLM stream (enc = prefill, ar = generated thinking tokens) and layer goes through one shared
bias-free Linear(Dc -> dim). film and adaln use per-layer token means: with both streams the
signature is [o, n, |o-n|, o*n] (o = enc, n = ar), else the stream alone. Predictor block i reads
VLM level round(i (L-1) / (depth-1)) of the L selected layers (the pyramid mapping), so every block is
conditioned even with one layer. Guidance is per sample: nothing here mixes samples of a batch.

Two initialisations (`guidance_init`), both an identity at step 0 (docs/train.md, "Guidance"):
  zero       the layer that outputs gamma/beta (film), the adaLN modulation or the cross-attention
             output is zero-initialised and ungated: its weights get a gradient at step 0.
  tanh-gate  the public release's form: a normally initialised MLP scaled by tanh(g_i), g_i = 0 at
             init; only g_i gets a gradient at step 0, so guidance opens as slowly as g_i grows.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def zero_linear(fan_in: int, fan_out: int) -> nn.Linear:
    """A Linear whose weight and bias start at zero: its output is 0 at init, its weight's gradient is not."""
    lin = nn.Linear(fan_in, fan_out)
    nn.init.zeros_(lin.weight)
    nn.init.zeros_(lin.bias)
    return lin


def pyramid_level(block: int, depth: int, levels: int) -> int:
    """VLM level read by predictor block `block`: round(block (L-1) / (depth-1)), halves rounded up."""
    if depth <= 1 or levels <= 1:
        return 0
    return int(math.floor(block * (levels - 1) / (depth - 1) + 0.5))


class Signature(nn.Module):
    """Per-layer means of each stream [B, L, Dc] -> [B, L, S] with S = dim (one stream) or 4 dim (two)."""

    def __init__(self, vlm_dim: int, dim: int, sources: list[str]):
        super().__init__()
        self.sources = list(sources)
        self.proj = nn.Linear(vlm_dim, dim, bias=False)
        self.out_dim = dim * (4 if len(self.sources) == 2 else 1)

    def forward(self, batch: dict) -> torch.Tensor:
        streams = [self.proj(batch[f"{s}_mean"]) for s in self.sources]  # each [B, L, dim]
        if len(streams) == 1:
            return streams[0]
        o, n = streams
        return torch.cat([o, n, (o - n).abs(), o * n], dim=-1)  # [B, L, 4 dim]


class BlockGuidance:
    """What each predictor block receives, computed once per batch."""

    def __init__(self, kind: str, per_level, depth: int, levels: int, gates: torch.Tensor | None = None,
                 per_block=None):
        self.kind, self.per_level, self.depth, self.levels = kind, per_level, depth, levels
        self.gates, self.per_block = gates, per_block

    def for_block(self, i: int) -> dict:
        level = pyramid_level(i, self.depth, self.levels)
        if self.kind == "film":
            return {"film": self.per_block[i]}
        if self.kind == "adaln":
            return {"ada": self.per_block[i]}
        tokens, mask = self.per_level[level]
        return {"ctx": (tokens, mask, None if self.gates is None else torch.tanh(self.gates[i]))}


class FiLM(nn.Module):
    """Per block: MLP(LN, S -> hidden, GELU, hidden -> 2 dim) on its level's signature -> gamma, beta.

    init "zero": the MLP's last layer starts at zero; "tanh-gate": gamma and beta are each scaled by
    tanh(g_i), g_i = 0 at init (the release). Either way x (1 + gamma) + beta is x at step 0.
    """

    def __init__(self, vlm_dim: int, dim: int, depth: int, sources: list[str], hidden: int, levels: int,
                 init: str = "zero"):
        super().__init__()
        self.sig = Signature(vlm_dim, dim, sources)
        self.depth, self.levels, self.dim = depth, levels, dim

        def last() -> nn.Linear:
            return zero_linear(hidden, 2 * dim) if init == "zero" else nn.Linear(hidden, 2 * dim)

        self.mlps = nn.ModuleList(nn.Sequential(nn.LayerNorm(self.sig.out_dim), nn.Linear(self.sig.out_dim, hidden),
                                                nn.GELU(), last()) for _ in range(depth))
        self.gates = nn.Parameter(torch.zeros(depth, 2)) if init == "tanh-gate" else None

    def forward(self, batch: dict) -> BlockGuidance:
        sig = self.sig(batch)  # [B, L, S]
        per_block = []
        for i, mlp in enumerate(self.mlps):
            gamma, beta = mlp(sig[:, pyramid_level(i, self.depth, self.levels)]).chunk(2, dim=-1)  # [B, dim] each
            gate = None
            if self.gates is not None:
                gate = torch.tanh(self.gates[i])  # [2]: gamma's and beta's
                gamma, beta = gate[0] * gamma, gate[1] * beta
            per_block.append((gamma, beta, gate))
        return BlockGuidance("film", None, self.depth, self.levels, per_block=per_block)


class AdaLN(nn.Module):
    """Per block: MLP on its level's signature -> shift, scale, gate for attention and MLP branches;
    the last layer is zero-initialised, so each block starts as a plain pre-norm block."""

    def __init__(self, vlm_dim: int, dim: int, depth: int, sources: list[str], hidden: int, levels: int):
        super().__init__()
        self.sig = Signature(vlm_dim, dim, sources)
        self.depth, self.levels = depth, levels
        self.mlps = nn.ModuleList()
        for _ in range(depth):
            self.mlps.append(nn.Sequential(nn.LayerNorm(self.sig.out_dim), nn.Linear(self.sig.out_dim, hidden), nn.GELU(),
                                           zero_linear(hidden, 6 * dim)))

    def forward(self, batch: dict) -> BlockGuidance:
        sig = self.sig(batch)  # [B, L, S]
        per_block = [mlp(sig[:, pyramid_level(i, self.depth, self.levels)]).chunk(6, dim=-1)
                     for i, mlp in enumerate(self.mlps)]
        return BlockGuidance("adaln", None, self.depth, self.levels, per_block=per_block)


class XAttnContext(nn.Module):
    """Projects VLM tokens per level for cross-attention: both streams concatenated along tokens, each
    with a learned stream embedding. init "tanh-gate": the gates tanh(g_i), g_i = 0 at init, live here;
    init "zero": no gate, the blocks' cross-attention output layers start at zero instead."""

    def __init__(self, vlm_dim: int, dim: int, depth: int, sources: list[str], levels: int, init: str = "zero"):
        super().__init__()
        self.sources, self.depth, self.levels = list(sources), depth, levels
        self.proj = nn.Linear(vlm_dim, dim, bias=False)
        self.stream = nn.Parameter(torch.zeros(len(self.sources), dim))
        self.gates = nn.Parameter(torch.zeros(depth)) if init == "tanh-gate" else None

    def forward(self, batch: dict) -> BlockGuidance:
        per_level = []
        for lv in range(self.levels):
            toks, masks = [], []
            for k, s in enumerate(self.sources):
                toks.append(self.proj(batch[f"{s}_tok"][:, lv]) + self.stream[k])  # [B, S_s, dim]
                masks.append(batch[f"{s}_mask"])  # [B, S_s]
            per_level.append((torch.cat(toks, dim=1), torch.cat(masks, dim=1)))
        return BlockGuidance("xattn", per_level, self.depth, self.levels, gates=self.gates)


def make_conditioner(kind: str, vlm_dim: int, dim: int, depth: int, sources: list[str], hidden: int, levels: int,
                     init: str = "zero"):
    """The conditioner for `kind`; adaLN is zero-initialised under either init (it has no gate to open)."""
    if kind == "film":
        return FiLM(vlm_dim, dim, depth, sources, hidden, levels, init)
    if kind == "adaln":
        return AdaLN(vlm_dim, dim, depth, sources, hidden, levels)
    if kind == "xattn":
        return XAttnContext(vlm_dim, dim, depth, sources, levels, init)
    return None
