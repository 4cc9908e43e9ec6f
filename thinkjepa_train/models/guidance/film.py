"""FiLM guidance (ours, the paper's): each predictor block is modulated by x (1 + gamma) + beta, with
gamma and beta from an MLP over its VLM level's signature."""

from __future__ import annotations

import torch
from torch import nn

from .base import BlockGuidance, GuidanceForm, Signature, block_level, zero_linear


class FiLM(GuidanceForm):
    """Per block: MLP(LN, S -> hidden, GELU, hidden -> 2 dim) on its level's signature -> gamma, beta.

    init "zero": the MLP's last layer starts at zero; "tanh-gate": gamma and beta are each scaled by
    tanh(g_i), g_i = 0 at init: one gate each, or with shared_gate one gate for both (the release's
    guidance_layer_scale). Either way x (1 + gamma) + beta is x at step 0.
    """

    name = "film"

    @classmethod
    def build(cls, cfg, vlm_dim, dim, depth, hidden, levels):
        return cls(vlm_dim, dim, depth, cfg.sources, hidden, levels, cfg.guidance_init, adapters=cfg.adapters,
                   signature=cfg.signature, layer_map=cfg.layer_map, shared_gate=cfg.shared_gate)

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
