"""adaLN guidance: each predictor block's norms get a shift, scale and gate per branch from an MLP over its
VLM level's signature (DiT's adaLN-Zero); zero-initialised under either --guidance-init (it has no gate
to open)."""

from __future__ import annotations

from torch import nn

from .base import BlockGuidance, GuidanceForm, Signature, block_level, zero_linear


class AdaLN(GuidanceForm):
    """Per block: MLP on its level's signature -> shift, scale, gate for attention and MLP branches;
    the last layer is zero-initialised, so each block starts as a plain pre-norm block."""

    name = "adaln"

    @classmethod
    def build(cls, cfg, vlm_dim, dim, depth, hidden, levels):
        return cls(vlm_dim, dim, depth, cfg.sources, hidden, levels, adapters=cfg.adapters, signature=cfg.signature,
                   layer_map=cfg.layer_map)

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
