"""Cross-attention guidance: each predictor block attends to its VLM level's tokens (both streams,
concatenated along tokens); it reads the stored tokens, not the cached means."""

from __future__ import annotations

import torch
from torch import nn

from .base import BlockGuidance, GuidanceForm


class XAttnContext(GuidanceForm):
    """Projects VLM tokens per level for cross-attention: both streams concatenated along tokens, each
    with a learned stream embedding. init "tanh-gate": the gates tanh(g_i), g_i = 0 at init, live here;
    init "zero": no gate, the blocks' cross-attention output layers start at zero instead."""

    name = "xattn"
    reads = "tokens"
    cross_attention = True
    batch_mean = False

    @classmethod
    def build(cls, cfg, vlm_dim, dim, depth, hidden, levels):
        return cls(vlm_dim, dim, depth, cfg.sources, levels, cfg.guidance_init, layer_map=cfg.layer_map)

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
