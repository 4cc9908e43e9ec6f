"""The latent predictor: context projection, a learned mask token per future position, 3D RoPE over
(time, height, width), frame-block-causal attention (a token at step t attends to steps <= t; or
`attention="full"`, bidirectional over context + queries as in the public release) through
scaled_dot_product_attention, and per-block hooks for FiLM, adaLN and cross-attention guidance.

Causal attention never computes the blocks a frame-causal mask hides (about half), forward or backward:
on CUDA through FlexAttention with a block mask (compiled once per shape), elsewhere, and with attention
dropout, by key prefixes (`frame_causal_attention`; FlexAttention has no CPU backward in torch 2.13), on
CPU through the flash kernel's forward and backward directly (`PrefixFlashAttention`).
`attention="causal-mask"` is the same pattern through a dense boolean mask, the reference both are
tested against and benchmarked beside.

Under causal attention the first steps of a context do not depend on what follows them, so a batch
whose contexts all begin with the same steps (the planner's candidates: the observed latents and the
executed actions) computes those once: `Predictor.prefix` keeps their keys and values per block, and
`forward(..., prefix=)` runs only the steps after them."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from thinkjepa_cache.infra.errors import UserError

from .actions import action_form as make_action_form

from .guidance import zero_linear


ROPE_LAYOUTS = ("axial", "vjepa2")
ROPE_POSITIONS = ("grid", "flat-v1", "flat-v2")


def token_positions(steps: int, grid: tuple[int, int], positions: str) -> tuple[torch.Tensor, ...]:
    """The three rotary coordinates of the N = steps*h*w tokens (flat index n = t*P + p, P = h*w):
    grid (t, row, col), ours; flat-v1 and flat-v2, what the release's V-JEPA 2 rotary code computes from
    the flat index under v1's and v2's grid arguments (REFERENCE 4b).

    v1 builds its blocks with grid_size = P and passes no grid, so the code splits n by P*P tokens per
    "frame" and P per "row": (n // P^2, n % P^2 // P, n % P) = (t // P, t % P, p), which is (0, t, p)
    while t < P. v2 passes (T, P, 1): (n // P, n % P, 0) = (t, p, 0)."""
    h, w = grid
    t, y, x = (a.reshape(-1).double() for a in torch.meshgrid(torch.arange(steps), torch.arange(h), torch.arange(w), indexing="ij"))
    if positions == "grid":
        return t, y, x
    p = y * w + x  # [N] the patch's flat index within its step
    if positions == "flat-v1":
        n = t * (h * w) + p  # [N] the flat token index
        P = float(h * w)
        return torch.div(n, P * P, rounding_mode="floor"), torch.div(n % (P * P), P, rounding_mode="floor"), n % P
    return t, p, torch.zeros_like(t)


@functools.lru_cache(maxsize=32)
def rope_tables(steps: int, grid: tuple[int, int], head_dim: int, layout: str = "axial", positions: str = "grid",
                base: float = 10000.0) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin [N, head_dim], one angle per channel, for the tokens in (t, y, x) order. Built once per
    shape (cached; callers must not modify them in place).

    Each of the three axes rotates d = 2*((head_dim//3)//2) channels; leftover channels get angle 0
    (not rotated). Channels (2k, 2k+1) rotate as a pair (`apply_rope`). layout "axial": a pair shares
    one frequency, base^(-2k/d). layout "vjepa2" (V-JEPA 2's and the release's): the d/2 frequencies
    base^(-j/(d/2)) are tiled twice over the axis' d channels, so a pair's two channels turn by
    different angles (REFERENCE 4b).
    """
    d_axis = 2 * ((head_dim // 3) // 2)
    if layout == "axial":
        freqs = (1.0 / base ** (torch.arange(0, d_axis, 2, dtype=torch.float64) / d_axis)).repeat_interleave(2)  # [d_axis]
    else:
        freqs = (1.0 / base ** (torch.arange(d_axis // 2, dtype=torch.float64) / (d_axis // 2))).repeat(2)  # [d_axis]
    ang = torch.cat([pos[:, None] * freqs for pos in token_positions(steps, grid, positions)], dim=1)  # [N, 3 d_axis]
    ang = F.pad(ang, (0, head_dim - ang.shape[1]))  # [N, head_dim]
    return ang.cos().float(), ang.sin().float()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs (2k, 2k+1) of x [B, H, N, hd] by their channels' angles in cos/sin [N, hd]:
    out_2k = x_2k cos_2k - x_2k+1 sin_2k, out_2k+1 = x_2k+1 cos_2k+1 + x_2k sin_2k+1."""
    rot = torch.stack((-x[..., 1::2], x[..., 0::2]), dim=-1).flatten(-2)  # [B, H, N, hd]
    return x * cos + rot * sin


def frame_causal_mask(steps: int, tokens_per_step: int, device=None) -> torch.Tensor:
    """[N, N] bool, True where query token i may attend to key token j: step(j) <= step(i)."""
    step = torch.arange(steps, device=device).repeat_interleave(tokens_per_step)
    return step[None, :] <= step[:, None]


@functools.lru_cache(maxsize=16)
def flex_block_mask(tokens: int, tokens_per_step: int, device: str):
    """FlexAttention's block mask of the frame-causal pattern over `tokens` tokens (built once per shape):
    128-token blocks, so a 256-token frame is two whole blocks and fully hidden blocks are skipped."""
    from torch.nn.attention.flex_attention import create_block_mask

    p = tokens_per_step

    def causal(b, h, q_idx, kv_idx):
        return kv_idx // p <= q_idx // p

    return create_block_mask(causal, None, None, tokens, tokens, device=device)


@functools.lru_cache(maxsize=1)
def compiled_flex():
    """flex_attention compiled (its fused kernel; uncompiled it materialises the scores)."""
    from torch.nn.attention.flex_attention import flex_attention

    return torch.compile(flex_attention, dynamic=False)


def flex_causal_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, tokens_per_step: int,
                          compiled: bool = True) -> torch.Tensor:
    """Frame-causal attention of q, k, v [B, H, N, hd] through FlexAttention's block mask."""
    from torch.nn.attention.flex_attention import flex_attention

    mask = flex_block_mask(q.shape[2], tokens_per_step, str(q.device))
    return (compiled_flex() if compiled else flex_attention)(q, k, v, block_mask=mask)  # [B, H, N, hd]


def use_flex(q: torch.Tensor, dropout: float) -> bool:
    """FlexAttention where it trains: CUDA, no attention dropout (it has none), torch with the module."""
    if not q.is_cuda or dropout > 0:
        return False
    try:
        import torch.nn.attention.flex_attention  # noqa: F401
    except ImportError:
        return False
    return True


class PrefixFlashAttention(torch.autograd.Function):
    """Frame-causal attention by key prefixes through the CPU flash kernel, forward and backward, with
    its gradients written into one dq and accumulated into one dk and dv. Through autograd, each prefix
    slice's backward fills a zero tensor of the whole q, k or v and adds it up: at batch 4 of the paper
    predictor those fills were 15% of the step (page faults on fresh 25 MB buffers)."""

    @staticmethod
    def forward(ctx, q, k, v, p: int):
        flash = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
        out = torch.empty_like(q)  # [B, H, N, hd]
        lses = []
        for lo in range(0, q.shape[2], p):
            o, lse = flash(q[:, :, lo:lo + p], k[:, :, :lo + p], v[:, :, :lo + p])  # [B, H, p, hd], [B, H, p]
            out[:, :, lo:lo + p] = o
            lses.append(lse)
        ctx.p = p
        ctx.save_for_backward(q, k, v, out, *lses)
        return out

    @staticmethod
    def backward(ctx, grad):
        q, k, v, out, *lses = ctx.saved_tensors
        p, backward = ctx.p, torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward
        dq, dk, dv = torch.empty_like(q), torch.zeros_like(k), torch.zeros_like(v)  # [B, H, N, hd]
        for lo, lse in zip(range(0, q.shape[2], p), lses):
            gq, gk, gv = backward(grad[:, :, lo:lo + p], q[:, :, lo:lo + p], k[:, :, :lo + p], v[:, :, :lo + p],
                                  out[:, :, lo:lo + p], lse, 0.0, False)
            dq[:, :, lo:lo + p] = gq
            dk[:, :, :lo + p] += gk
            dv[:, :, :lo + p] += gv
        return dq, dk, dv, None


def frame_causal_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, tokens_per_step: int,
                           dropout: float = 0.0, flex: bool | None = None) -> torch.Tensor:
    """Attention of q, k, v [B, H, N, hd] in which the queries of step t see the keys of steps <= t.
    FlexAttention (flex None: where `use_flex` says) or one unmasked attention per step on its key
    prefix: no mask is built and no hidden block is computed (the dense-mask form computes all steps^2
    blocks; these compute steps (steps + 1) / 2). On CPU without dropout the prefixes run through the
    flash kernel directly (`PrefixFlashAttention`), elsewhere through SDPA and autograd."""
    if flex or (flex is None and use_flex(q, dropout)):
        return flex_causal_attention(q, k, v, tokens_per_step)
    p = tokens_per_step
    if q.device.type == "cpu" and dropout == 0:
        if torch.is_autocast_enabled("cpu"):  # what SDPA would run under autocast
            q, k, v = (t.to(torch.get_autocast_dtype("cpu")) for t in (q, k, v))
        return PrefixFlashAttention.apply(q, k, v, p)
    return sdpa_by_key_prefixes(q, k, v, p, dropout)


def sdpa_by_key_prefixes(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, tokens_per_step: int,
                         dropout: float = 0.0) -> torch.Tensor:
    """Frame-causal attention of q [B, H, n, hd] over keys k, v [B, H, m + n, hd], one SDPA per query step
    on its key prefix: the first m keys belong to earlier steps (0 but for a Prefix's), seen by every query;
    the queries of step j also see the keys of steps <= j."""
    p, m = tokens_per_step, k.shape[2] - q.shape[2]
    outs = [F.scaled_dot_product_attention(q[:, :, lo:lo + p], k[:, :, :m + lo + p], v[:, :, :m + lo + p], dropout_p=dropout)
            for lo in range(0, q.shape[2], p)]  # each [B, H, p, hd]
    return torch.cat(outs, dim=2)  # [B, H, n, hd]


@dataclass
class Prefix:
    """The keys and values [1, H, steps * tokens_per_step, hd] of a context's first `steps` steps, per block
    (`Predictor.prefix`): what every later token of a batch sharing those steps attends to."""

    steps: int
    kv: list[tuple[torch.Tensor, torch.Tensor]]


class Attention(nn.Module):
    """Self-attention with RoPE; dropout (training only) on the attention weights and after the output
    projection, where V-JEPA 2's blocks put it."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)
        self.flex: bool | None = None  # None: FlexAttention where it trains (CUDA); False: key prefixes (benchmarks)

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, pattern, prefix=None,
                keep: list | None = None) -> torch.Tensor:
        """`pattern`: None (full), an int (frame-causal with that many tokens per step, by key prefixes)
        or a bool mask [N, N] (the dense reference). `prefix`: the keys and values (a Prefix's, one block's)
        of earlier steps, frame-causal only; `keep`: a list this call's keys and values are appended to."""
        b, n, d = x.shape
        q, k, v = (t.transpose(1, 2) for t in self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).unbind(2))  # [B, H, N, hd]
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)  # (unbind's backward stacks; indexing zero-fills 3x)
        if keep is not None:
            keep.append((k, v))
        dropout = self.dropout if self.training else 0.0
        if prefix is not None:
            pk, pv = prefix  # [1, H, m, hd]
            k, v = torch.cat([pk.expand(b, -1, -1, -1), k], dim=2), torch.cat([pv.expand(b, -1, -1, -1), v], dim=2)
            out = sdpa_by_key_prefixes(q, k, v, pattern, dropout)
        elif isinstance(pattern, int):
            out = frame_causal_attention(q, k, v, pattern, dropout, self.flex)
        else:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=pattern, dropout_p=dropout)
        return self.drop(self.proj(out.transpose(1, 2).reshape(b, n, d)))  # [B, N, D]


class DropPath(nn.Module):
    """Stochastic depth: in training, a residual branch is dropped for a whole sample with probability p
    (the kept ones scaled by 1/(1-p)); the identity in evaluation."""

    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = x.new_empty(x.shape[0], *(1,) * (x.dim() - 1)).bernoulli_(1.0 - self.p)  # [B, 1, 1]
        return x * keep / (1.0 - self.p)


class CrossAttention(nn.Module):
    """Predictor tokens attend to projected VLM tokens; padding and dropped tokens are masked out.
    Both sides are layer-normed: raw decoder-layer states grow with depth (layer 27 before the final
    RMSNorm is far larger than layer 0), and unnormalised keys saturate the softmax. zero_out: the
    output layer starts at zero (the ungated, zero-initialised guidance)."""

    def __init__(self, dim: int, heads: int, zero_out: bool = False):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(dim)
        self.ctx_norm = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = zero_linear(dim, dim) if zero_out else nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, ctx_mask: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        s, hd = ctx.shape[1], d // self.heads
        q = self.q(self.norm(x)).reshape(b, n, self.heads, hd).transpose(1, 2)  # [B, H, N, hd]
        kv = self.kv(self.ctx_norm(ctx)).reshape(b, s, 2, self.heads, hd).permute(2, 0, 3, 1, 4)  # [2, B, H, S, hd]
        mask = ctx_mask[:, None, None, :]  # [B, 1, 1, S]
        out = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=mask)
        # a sample with no VLM token left attends to nothing: its output is zero, not NaN
        out = torch.where(ctx_mask.any(1)[:, None, None, None], out, torch.zeros_like(out))
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


def relative_change(delta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """||delta|| / ||x|| per sample (norms over tokens and channels), averaged over the batch."""
    return (delta.float().flatten(1).norm(dim=1) / x.float().flatten(1).norm(dim=1).clamp(min=1e-12)).mean()


class Block(nn.Module):
    """Pre-norm transformer block. film: x*(1+gamma)+beta before it; adaln: shift/scale/gate per branch;
    xattn: a cross-attention branch after self-attention (tanh-gated, or ungated with a zero output layer).

    With `stats` (a dict) the block also records the size of its guidance and the guidance's change
    relative to the activation it modulates (docs/train.md, "Reading the guidance diagnostics").
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float, xattn: bool, xattn_zero: bool = False,
                 norm_eps: float = 1e-5, drop_path: float = 0.0):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim, eps=norm_eps), nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, heads, dropout)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim),
                                 nn.Dropout(dropout))
        self.drop_path = DropPath(drop_path)
        self.xattn = CrossAttention(dim, heads, zero_out=xattn_zero) if xattn else None

    def forward(self, x, cos, sin, pattern, film=None, ada=None, ctx=None, stats: dict | None = None, prefix=None,
                keep: list | None = None):
        if film is not None:
            gamma, beta, gate = film  # [B, D], [B, D] (gated already), and tanh(g) [2] or None
            delta = x * gamma[:, None] + beta[:, None]  # [B, N, D]: x (1 + gamma) + beta - x
            if stats is not None:
                stats.update(gamma=gamma.abs().mean(), beta=beta.abs().mean(), ratio=relative_change(delta, x))
                if gate is not None:
                    stats.update(gate=gate.abs().mean())
            x = x + delta
        h = self.norm1(x)
        if ada is not None:
            sh1, sc1, g1, sh2, sc2, g2 = (a if a.dim() == 3 else a[:, None] for a in ada)  # [B, 1 or N, D] each
            mod1 = h * (1 + sc1) + sh1
            if stats is not None:
                stats.update(scale=(sc1.abs().mean() + sc2.abs().mean()) / 2, shift=(sh1.abs().mean() + sh2.abs().mean()) / 2,
                             gate=(g1.abs().mean() + g2.abs().mean()) / 2, ratio=relative_change(mod1 - h, h))
            x = x + self.drop_path((1 + g1) * self.attn(mod1, cos, sin, pattern, prefix, keep))
        else:
            x = x + self.drop_path(self.attn(h, cos, sin, pattern, prefix, keep))
        if self.xattn is not None and ctx is not None:
            tokens, tmask, gate = ctx  # gate: tanh(g_i), or None when ungated
            branch = self.xattn(x, tokens, tmask)  # [B, N, D]
            if gate is not None:
                branch = gate * branch
            if stats is not None:
                stats.update(ratio=relative_change(branch, x), **({"gate": gate.abs()} if gate is not None else {}))
            x = x + branch
        h = self.norm2(x)
        if ada is not None:
            return x + self.drop_path((1 + g2) * self.mlp(h * (1 + sc2) + sh2))
        return x + self.drop_path(self.mlp(h))


class GuidanceProbe:
    """Accumulates each block's guidance statistics over the batches of one evaluation."""

    def __init__(self):
        self.sums: dict[int, dict[str, float]] = {}
        self.counts: dict[int, int] = {}

    def add(self, block: int, stats: dict) -> None:
        acc = self.sums.setdefault(block, {})
        for k, v in stats.items():
            acc[k] = acc.get(k, 0.0) + float(v)
        self.counts[block] = self.counts.get(block, 0) + 1

    def summary(self) -> list[dict]:
        """One row per block: {"block": i, "ratio": ..., and gamma/beta (film), scale/shift/gate (adaln), gate}."""
        return [{"block": i, **{k: v / self.counts[i] for k, v in self.sums[i].items()}} for i in sorted(self.sums)]


class Predictor(nn.Module):
    """Past latents [B, tp, P, D] (+ guidance) -> predicted latents [B, tf, P, D] for the next tf steps.

    rope / rope_positions: the rotary layout and coordinates (`rope_tables`); norm_eps, drop_path (the
    last block's rate, linspace from 0) and dropout: the blocks' details; init "torch" (PyTorch's
    defaults, a trunc-normal mask token) or "release" (trunc-normal 0.02 Linear weights, zero biases, a
    zero mask token, each block's attn.proj and fc2 weights divided by sqrt(2 (i + 1)))."""

    def __init__(self, in_dim: int, dim: int, depth: int, heads: int, grid: tuple[int, int], mlp_ratio: float = 4.0,
                 dropout: float = 0.0, xattn: bool = False, action_dim: int = 0, xattn_zero: bool = False,
                 attention: str = "causal", rope: str = "axial", rope_positions: str = "grid", norm_eps: float = 1e-5,
                 drop_path: float = 0.0, init: str = "torch", standardise_actions: bool = False,
                 action_form: str = "add"):
        super().__init__()
        if dim % heads or (dim // heads) % 2:
            raise UserError(f"--dim {dim} must split into --heads {heads} heads of even width (e.g. --dim {heads * 16})")
        self.dim, self.depth, self.heads, self.grid = dim, depth, heads, grid
        self.attention = attention  # causal (by key prefixes) | causal-mask (the dense reference) | full
        self.rope, self.rope_positions = rope, rope_positions
        self.in_proj = nn.Linear(in_dim, dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dim))
        if init != "release":
            nn.init.trunc_normal_(self.mask_token, std=0.02)
        self.action_proj = nn.Linear(action_dim, dim) if action_dim else None
        self.action_form = make_action_form(action_form, dim, depth) if action_dim else None  # models/actions.py
        if action_dim and standardise_actions:  # set from the train split by fit (set_action_stats), saved with the weights
            self.register_buffer("action_mean", torch.zeros(action_dim))
            self.register_buffer("action_std", torch.ones(action_dim))
        rates = torch.linspace(0, drop_path, depth).tolist() if depth > 1 else [drop_path] * depth
        self.blocks = nn.ModuleList(Block(dim, heads, mlp_ratio, dropout, xattn, xattn_zero, norm_eps, rates[i])
                                    for i in range(depth))
        self.norm = nn.LayerNorm(dim, eps=norm_eps)
        self.out_proj = nn.Linear(dim, in_dim)
        self.probe: GuidanceProbe | None = None  # set during evaluation to record guidance statistics
        if init == "release":
            self._release_init()

    def _release_init(self) -> None:
        """The release's initialisation of the predictor body (the guidance modules keep their own)."""
        guidance = {id(m) for b in self.blocks if b.xattn is not None for m in b.xattn.modules()}
        for m in self.modules():
            if id(m) in guidance:
                continue
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        with torch.no_grad():
            for i, blk in enumerate(self.blocks):
                blk.attn.proj.weight.div_((2.0 * (i + 1)) ** 0.5)
                blk.mlp[3].weight.div_((2.0 * (i + 1)) ** 0.5)

    def rotary(self, steps: int, p: int, extra: int) -> tuple[torch.Tensor, torch.Tensor]:
        """cos/sin for the tokens in order; with `extra` action tokens first in each step, those at (t, 0, 0)."""
        hd = self.dim // self.heads
        cos, sin = rope_tables(steps, self.grid, hd, self.rope, self.rope_positions)  # [steps*P, hd]
        if not extra:
            return cos, sin
        acos, asin = rope_tables(steps, (1, 1), hd, self.rope, "grid")  # [steps, hd]: (t, 0, 0)

        def interleave(act, patch):
            return torch.cat([act[:, None].expand(steps, extra, hd), patch.reshape(steps, p, hd)], 1).reshape(-1, hd)

        return interleave(acos, cos), interleave(asin, sin)

    @torch.no_grad()
    def set_action_stats(self, actions: torch.Tensor) -> None:
        """The standardisation's statistics from actions [N, action_dim] (the train split's); a dimension
        that never varies keeps std 1."""
        std = actions.std(0)
        self.action_mean.copy_(actions.mean(0))
        self.action_std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, past: torch.Tensor, future_steps: int, guidance=None, actions: torch.Tensor | None = None,
                prefix: Prefix | None = None) -> torch.Tensor:
        """Past latents [B, tp, P, D] and actions [B, tp + future_steps, A] -> the next future_steps latents
        [B, tf, P, D]. With `prefix` (the first prefix.steps steps of every sample's context and actions,
        `self.prefix`) those steps of past and actions are not read: only the steps after them run."""
        s = prefix.steps if prefix is not None else 0
        tp = past.shape[1]
        out = self._run(past[:, s:], future_steps, guidance, actions, s, prefix.kv if prefix is not None else None)
        return out[:, tp - s:]  # [B, tf, P, D]

    @torch.no_grad()
    def prefix(self, past: torch.Tensor, guidance=None, actions: torch.Tensor | None = None) -> Prefix:
        """The keys and values of a context's steps past [1, s, P, D] (with actions [1, s, A]), computed once
        for every sample of a batch whose contexts begin with them: frame-causal attention only (under
        full attention early steps attend to later ones)."""
        if self.attention != "causal":
            raise ValueError(f"a shared prefix needs attention 'causal', not {self.attention!r}")
        kept: list = []
        self._run(past, 0, guidance, actions, 0, None, kept)
        return Prefix(past.shape[1], kept)

    def _run(self, past: torch.Tensor, future_steps: int, guidance, actions, start: int, prefix: list | None,
             keep: list | None = None) -> torch.Tensor:
        """The blocks over steps start.. of a window: past [B, tp', P, D] (the context's steps from `start`),
        then future_steps mask-token steps; actions [B, start + tp' + future_steps, A] (from step 0).
        Returns the output latents of those steps [B, tp' + future_steps, P, D]."""
        b, tp, p, _ = past.shape
        steps = tp + future_steps  # the steps that run here
        x = self.in_proj(past).reshape(b, tp * p, self.dim)  # [B, tp*P, dim]
        q = self.mask_token.expand(b, future_steps * p, self.dim)  # [B, tf*P, dim]
        x = torch.cat([x, q], dim=1)  # [B, (tp+tf)*P, dim]
        a = None
        if self.action_proj is not None:
            if actions is None or actions.shape[1] != start + steps:
                raise ValueError(f"action-conditioned predictor needs actions for {start + steps} steps")
            actions = actions[:, start:]
            if hasattr(self, "action_mean"):
                actions = (actions - self.action_mean) / self.action_std
            a = self.action_proj(actions)  # [B, steps, dim]
            x = self.action_form.inject(x, a, p)  # [B, steps*(P + extra), dim]
        form = self.action_form  # None exactly when the predictor takes no actions
        extra = form.extra_tokens if form is not None else 0
        per_step = p + extra  # tokens a step
        cos, sin = self.rotary(start + steps, p, extra)
        cos, sin = cos[start * per_step:].to(x.device, x.dtype), sin[start * per_step:].to(x.device, x.dtype)
        pattern = per_step if self.attention == "causal" else frame_causal_mask(steps, per_step, x.device) \
            if self.attention == "causal-mask" else None  # the dense mask only for the reference form
        for i, blk in enumerate(self.blocks):
            g = guidance.for_block(i) if guidance is not None else {}
            stats = {} if self.probe is not None and g else None  # the guidance's statistics, not the actions'
            m = form.modulation(i, a, p) if form is not None else None
            if m is not None:  # the actions' per-token modulation beside the guidance's per-sample one
                g = {**g, "ada": tuple(mi + (gi[:, None] if gi.dim() == 2 else gi) for mi, gi in zip(m, g["ada"]))
                     if "ada" in g else m}
            x = blk(x, cos, sin, pattern, stats=stats, prefix=None if prefix is None else prefix[i], keep=keep, **g)
            if stats:
                self.probe.add(i, stats)
        if form is not None:
            x = form.strip(x, steps, p)  # [B, steps*P, dim]
        return self.out_proj(self.norm(x)).reshape(b, steps, p, -1)  # [B, steps, P, D]
