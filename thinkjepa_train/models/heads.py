"""Task heads over V-JEPA latents (observed, then predicted) and the VLM-only baseline head."""

from __future__ import annotations

import torch
from torch import nn

from thinkjepa_cache.infra.errors import UserError


class AttentionPool(nn.Module):
    """A learned query attends over tokens [B, N, D] -> [B, D]."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        heads = heads if dim % heads == 0 else 1
        self.query = nn.Parameter(torch.zeros(1, 1, dim))
        nn.init.trunc_normal_(self.query, std=0.02)
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        kv = self.norm(tokens)
        out, _ = self.attn(self.query.expand(len(tokens), -1, -1), kv, kv, need_weights=False)
        return out[:, 0]


class ContactHead(nn.Module):
    """Binary contact readout: attention pooling over all tokens of the latents [B, T, P, D] -> logit [B].

    Tokens get a learned (step, patch) position embedding first: pooling is otherwise blind to where
    and when things are, and V-JEPA's RoPE leaves no explicit position in its output tokens.
    """

    def __init__(self, dim: int, steps: int, patches: int, hidden: int = 256, heads: int = 8):
        super().__init__()
        self.pos = nn.Parameter(torch.zeros(1, steps, patches, dim))
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.pool = AttentionPool(dim, heads)
        self.mlp = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 1))

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        x = latents + self.pos[:, :latents.shape[1]]  # [B, T, P, D]
        return self.mlp(self.pool(x.flatten(1, 2)))[:, 0]  # [B]


class TrajectoryHead(nn.Module):
    """The paper's head: attention pooling per step (learned query) -> MLP -> stride-2 temporal average
    pool -> linear to the future trajectory [B, frames, J, 3] (world frame, metres)."""

    def __init__(self, dim: int, steps: int, patches: int, frames: int, joints: int, hidden: int = 256, heads: int = 8):
        super().__init__()
        self.frames, self.joints = frames, joints
        self.pos = nn.Parameter(torch.zeros(1, patches, dim))  # per patch, as in ContactHead
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.pool = AttentionPool(dim, heads)
        self.mlp = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, hidden))
        self.tpool = nn.AvgPool1d(2, stride=2, ceil_mode=True)
        self.out = nn.Linear(hidden * -(-steps // 2), frames * joints * 3)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        b, t, p, d = latents.shape
        per_step = self.pool(latents.reshape(b * t, p, d) + self.pos).reshape(b, t, d)  # [B, T, D]
        h = self.mlp(per_step).transpose(1, 2)  # [B, H, T]
        h = self.tpool(h).flatten(1)  # [B, H * ceil(T/2)]
        return self.out(h).reshape(b, self.frames, self.joints, 3)


class ReleaseTrajectoryHead(nn.Module):
    """The release's trajectory head (`cls_model`), same module names: per step, a learned query attends
    over the step's tokens (8 heads), LN, Linear + GELU + dropout, a residual per-step MLP (no mixing
    over time), optionally AvgPool1d(2, 2) over steps, LN, Linear to the joints of `frames / steps'`
    frames per output step (one frame per step in the release: Linear 1024 -> 52 x 3)."""

    def __init__(self, dim: int, steps: int, frames: int, joints: int, pool: bool, dropout: float = 0.1, heads: int = 8):
        super().__init__()
        out_steps = steps // 2 if pool else steps
        if out_steps == 0 or frames % out_steps:
            raise UserError(f"--head release: {steps} input steps{' pooled by 2' if pool else ''} do not divide the "
                            f"{frames} future frames")
        self.frames, self.joints = frames, joints
        self.token_query = nn.Parameter(torch.randn(1, 1, dim))
        self.token_attn = nn.MultiheadAttention(dim, heads if dim % heads == 0 else 1, dropout=dropout, batch_first=True)
        self.ln_in = nn.LayerNorm(dim)
        self.mlp_in = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Dropout(dropout))
        self.temporal_mlp = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Dropout(dropout),
                                          nn.Linear(dim, dim), nn.GELU(), nn.Dropout(dropout))
        self.time_pool = nn.AvgPool1d(2, stride=2) if pool else None
        self.ln_out = nn.LayerNorm(dim)
        self.fc_out = nn.Linear(dim, frames // out_steps * joints * 3)
        nn.init.xavier_uniform_(self.fc_out.weight)
        nn.init.zeros_(self.fc_out.bias)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        b, t, p, d = latents.shape
        q = self.token_query.expand(b * t, -1, -1)  # [B T, 1, D]
        kv = latents.reshape(b * t, p, d)
        x, _ = self.token_attn(q, kv, kv, need_weights=False)  # [B T, 1, D]
        x = self.mlp_in(self.ln_in(x.reshape(b, t, d)))  # [B, T, D]
        x = x + self.temporal_mlp(x)
        if self.time_pool is not None:
            x = self.time_pool(x.transpose(1, 2)).transpose(1, 2)  # [B, T/2, D]
        return self.fc_out(self.ln_out(x)).reshape(b, self.frames, self.joints, 3)  # [B, frames, J, 3]


class VLMOnlyHead(nn.Module):
    """Baseline with no JEPA path: an MLP on the VLM signature of every selected layer -> the task output."""

    def __init__(self, signature: nn.Module, levels: int, out_shape: tuple[int, ...], hidden: int = 256):
        super().__init__()
        self.sig, self.out_shape = signature, out_shape
        n = signature.out_dim * levels
        self.mlp = nn.Sequential(nn.LayerNorm(n), nn.Linear(n, hidden), nn.GELU(), nn.Linear(hidden, int(torch.tensor(out_shape).prod())))

    def forward(self, batch: dict) -> torch.Tensor:
        sig = self.sig(batch).flatten(1)  # [B, L*S]
        return self.mlp(sig).reshape(len(sig), *self.out_shape)
