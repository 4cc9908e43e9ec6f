"""VLM guidance for the predictor: film, adaln, xattn (none = no conditioner).

Every VLM stream (enc = prefill, ar = generated thinking tokens) and layer goes through a bias-free
Linear(Dc -> dim): one shared by the streams (adapters "shared", ours) or one per stream ("separate",
the release's). film and adaln use per-layer token means: with both streams the signature is
[o, n, |o-n|, o*n] (o = enc, n = ar), else the stream alone (signature "streams"), or always the four
parts with a missing stream as zeros (signature "four", the release's: [o, 0, |o|, 0]). Predictor block
i reads VLM level round(i (L-1) / (depth-1)) of the L selected layers (layer_map "pyramid"), so every
block is conditioned even with one layer; layer_map "index" (release v1): block i reads level i, and
blocks past the last level get the zero signature (a learned constant). Guidance is per sample: nothing
here mixes samples of a batch (the v1 batch mean is the world model's explicit option).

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


class FiLM(nn.Module):
    """Per block: MLP(LN, S -> hidden, GELU, hidden -> 2 dim) on its level's signature -> gamma, beta.

    init "zero": the MLP's last layer starts at zero; "tanh-gate": gamma and beta are each scaled by
    tanh(g_i), g_i = 0 at init: one gate each, or with shared_gate one gate for both (the release's
    guidance_layer_scale). Either way x (1 + gamma) + beta is x at step 0.
    """

    def __init__(self, vlm_dim: int, dim: int, depth: int, sources: list[str], hidden: int, levels: int,
                 init: str = "zero", adapters: str = "shared", signature: str = "streams", layer_map: str = "pyramid",
                 shared_gate: bool = False):
        super().__init__()
        self.sig = Signature(vlm_dim, dim, sources, adapters, signature)
        self.depth, self.levels, self.dim, self.layer_map = depth, levels, dim, layer_map

        def last() -> nn.Linear:
            return zero_linear(hidden, 2 * dim) if init == "zero" else nn.Linear(hidden, 2 * dim)

        self.mlps = nn.ModuleList(nn.Sequential(nn.LayerNorm(self.sig.out_dim), nn.Linear(self.sig.out_dim, hidden),
                                                nn.GELU(), last()) for _ in range(depth))
        self.gates = nn.Parameter(torch.zeros(depth, 1 if shared_gate else 2)) if init == "tanh-gate" else None

    def forward(self, batch: dict) -> BlockGuidance:
        sig = self.sig(batch)  # [B, L, S]
        per_block = []
        for i, mlp in enumerate(self.mlps):
            level = block_level(i, self.depth, self.levels, self.layer_map)
            gamma, beta = mlp(self.sig.at(sig, level)).chunk(2, dim=-1)  # [B, dim] each
            gate = None
            if self.gates is not None:
                gate = torch.tanh(self.gates[i])  # [2]: gamma's and beta's, or [1]: one for both
                gamma, beta = gate[0] * gamma, gate[-1] * beta
            per_block.append((gamma, beta, gate))
        return BlockGuidance("film", None, self.depth, self.levels, per_block=per_block)


class AdaLN(nn.Module):
    """Per block: MLP on its level's signature -> shift, scale, gate for attention and MLP branches;
    the last layer is zero-initialised, so each block starts as a plain pre-norm block."""

    def __init__(self, vlm_dim: int, dim: int, depth: int, sources: list[str], hidden: int, levels: int,
                 adapters: str = "shared", signature: str = "streams", layer_map: str = "pyramid"):
        super().__init__()
        self.sig = Signature(vlm_dim, dim, sources, adapters, signature)
        self.depth, self.levels, self.layer_map = depth, levels, layer_map
        self.mlps = nn.ModuleList()
        for _ in range(depth):
            self.mlps.append(nn.Sequential(nn.LayerNorm(self.sig.out_dim), nn.Linear(self.sig.out_dim, hidden), nn.GELU(),
                                           zero_linear(hidden, 6 * dim)))

    def forward(self, batch: dict) -> BlockGuidance:
        sig = self.sig(batch)  # [B, L, S]
        per_block = [mlp(self.sig.at(sig, block_level(i, self.depth, self.levels, self.layer_map))).chunk(6, dim=-1)
                     for i, mlp in enumerate(self.mlps)]
        return BlockGuidance("adaln", None, self.depth, self.levels, per_block=per_block)


class XAttnContext(nn.Module):
    """Projects VLM tokens per level for cross-attention: both streams concatenated along tokens, each
    with a learned stream embedding. init "tanh-gate": the gates tanh(g_i), g_i = 0 at init, live here;
    init "zero": no gate, the blocks' cross-attention output layers start at zero instead."""

    def __init__(self, vlm_dim: int, dim: int, depth: int, sources: list[str], levels: int, init: str = "zero",
                 layer_map: str = "pyramid"):
        super().__init__()
        self.sources, self.depth, self.levels, self.layer_map = list(sources), depth, levels, layer_map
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
        return BlockGuidance("xattn", per_level, self.depth, self.levels, gates=self.gates, layer_map=self.layer_map)


def make_conditioner(cfg, vlm_dim: int, dim: int, depth: int, hidden: int, levels: int):
    """The conditioner of cfg.conditioning; adaLN is zero-initialised under either init (it has no gate
    to open)."""
    kind, sources = cfg.conditioning, cfg.sources
    style = dict(adapters=cfg.adapters, signature=cfg.signature, layer_map=cfg.layer_map)
    if kind == "film":
        return FiLM(vlm_dim, dim, depth, sources, hidden, levels, cfg.guidance_init, shared_gate=cfg.shared_gate, **style)
    if kind == "adaln":
        return AdaLN(vlm_dim, dim, depth, sources, hidden, levels, **style)
    if kind == "xattn":
        return XAttnContext(vlm_dim, dim, depth, sources, levels, cfg.guidance_init, layer_map=cfg.layer_map)
    return None
