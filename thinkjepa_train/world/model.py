"""The trained model: predictor + guidance + task head, or a baseline; what each kind of model is made
of and how it predicts is its kind's (models/kinds.py)."""

from __future__ import annotations

import inspect
from dataclasses import replace

import torch
from torch import nn

from thinkjepa_cache.infra.errors import UserError

from ..config.layout import Layout
from ..config.settings import TrainConfig
from ..models.guidance import Signature, check_conditioning, guidance_form, make_conditioner
from ..models.heads import VLMOnlyHead
from ..models.kinds import model_kind
from ..models.predictor import Predictor
from ..tasks import Task, check_task, get_task


def check_registered(cfg: TrainConfig) -> TrainConfig:
    """Check the names a config gives that registries own (--task: tasks, --conditioning: models.guidance),
    after cfg.validate(); returns cfg."""
    check_task(cfg)
    check_conditioning(cfg)
    return cfg


def resolve_dims(cfg: TrainConfig, layout: Layout) -> dict:
    """Predictor size: the config's, else the paper's 384/12/6 (hidden 512) for wide latents, small for tiny stores."""
    paper = layout.dim >= 768
    dim = cfg.dim or (384 if paper else 64)
    heads = cfg.heads or (6 if paper else 4)
    return {"dim": dim, "depth": cfg.depth or (12 if paper else 4), "heads": heads,
            "cond_hidden": cfg.cond_hidden or (512 if dim == 384 else 2 * dim)}


def frames_view(layout: Layout) -> Layout:
    """The layout with each tubelet step's P tokens seen as frames_per_step frames of P/frames_per_step
    tokens (the first P/f tokens, the top rows, are the first frame): the release's [frames, 128] view."""
    f, (h, w) = layout.frames_per_step, layout.grid
    if f == 1:
        return layout
    if h % f:
        raise UserError(f"--latent-view frames: the {h}x{w} patch grid does not split into {f} frames of whole rows")
    if layout.action_dim:
        raise UserError("--latent-view frames: actions are per tubelet step; use --latent-view tubelet")
    return replace(layout, past_steps=layout.past_steps * f, future_steps=layout.future_steps * f,
                   stored_future_steps=layout.stored_future_steps * f, patches=layout.patches // f, grid=(h // f, w),
                   frames_per_step=1)


def batch_mean_guidance(batch: dict, sources: list[str]) -> dict:
    """Release v1's guidance: every sample gets the batch's VLM features. v1 averages the zero-padded
    token arrays over the batch, then takes the mean over the positions any sample fills; with each
    sample's mean m_b over its n_b tokens that is sum_b n_b m_b / (B max_b n_b), for every sample."""
    out = dict(batch)
    for s in sources:
        mean, n = batch[f"{s}_mean"], batch[f"{s}_count"].to(batch[f"{s}_mean"].dtype)  # [B, L, Dc], [B]
        shared = (mean * n[:, None, None]).sum(0) / (len(n) * n.max().clamp(min=1.0))  # [L, Dc]
        out[f"{s}_mean"] = shared.expand_as(mean)
    return out


class WorldModel(nn.Module):
    """The predictor, its guidance and the task's head; what the head is and what it outputs is the task's.

    `layout` is the data's; the model works in `self.layout`, the data's or (--latent-view frames) its
    frames view: batches are turned into it on the way in and predicted latents back on the way out."""

    def __init__(self, cfg: TrainConfig, layout: Layout, task: Task | str):
        super().__init__()
        task = get_task(task) if isinstance(task, str) else task
        task.check_config(cfg)
        if cfg.standardise_actions and not layout.action_dim:
            raise UserError("--standardise-actions: this store holds no actions (targets/actions); it is for an "
                            "action-conditioned rollout run")
        if cfg.action_form != "add" and not layout.action_dim:
            raise UserError(f"--action-form {cfg.action_form}: this store holds no actions (targets/actions); it is for an "
                            "action-conditioned rollout run")
        if cfg.rollout_weight and not task.blockwise:
            raise UserError(f"--rollout-weight trains on a recursive rollout of blocks: the rollout task's, not {task.name}'s")
        self.cfg, self.task, self.data_layout, self.kind = cfg, task, layout, model_kind(cfg)
        self.layout = layout = frames_view(layout) if cfg.latent_view == "frames" else layout
        dims = resolve_dims(cfg, layout)
        self.dims = dims
        d, levels = layout.dim, max(1, len(layout.vlm_layers))
        self.predictor = None
        form = guidance_form(cfg)  # None: no guidance
        if self.kind.has_predictor and task.needs_predictor(cfg):
            self.predictor = Predictor(d, dims["dim"], dims["depth"], dims["heads"], layout.grid, cfg.mlp_ratio,
                                       cfg.dropout, xattn=form is not None and form.cross_attention, action_dim=layout.action_dim,
                                       xattn_zero=cfg.guidance_init == "zero", attention=cfg.attention, rope=cfg.rope,
                                       rope_positions=cfg.rope_positions, norm_eps=cfg.norm_eps, drop_path=cfg.drop_path,
                                       init=cfg.init, standardise_actions=cfg.standardise_actions,
                                       action_form=cfg.action_form)
            if cfg.predict_change:  # the change starts at zero: the untrained model is persistence
                nn.init.zeros_(self.predictor.out_proj.weight)
                nn.init.zeros_(self.predictor.out_proj.bias)
        self.conditioner = None
        if self.predictor is not None:
            self.conditioner = make_conditioner(cfg, layout.vlm_dim, dims["dim"], dims["depth"], dims["cond_hidden"], levels)
        self.head = self.vlm_head = None
        if self.kind.vlm_head:
            self.vlm_head = VLMOnlyHead(Signature(layout.vlm_dim, dims["dim"], cfg.sources, cfg.adapters, cfg.signature),
                                        levels, task.vlm_head_shape(layout))
        else:
            self.head = task.head(cfg, layout, predicts=self.predicts)

    def to_view(self, latents: torch.Tensor) -> torch.Tensor:
        """[B, T, P, D] data latents -> the model's view ([B, T f, P / f, D] with --latent-view frames)."""
        if self.layout is self.data_layout:
            return latents
        b, t, _, d = latents.shape
        return latents.reshape(b, t * self.data_layout.frames_per_step, self.layout.patches, d)

    def from_view(self, latents: torch.Tensor) -> torch.Tensor:
        """The model's view -> [B, T, P, D] data latents."""
        if self.layout is self.data_layout:
            return latents
        b, t, _, d = latents.shape
        return latents.reshape(b, t // self.data_layout.frames_per_step, self.data_layout.patches, d)

    @property
    def predicts(self) -> bool:
        """Whether the model predicts future latents (its predictor, or a kind that copies them)."""
        return self.predictor is not None if self.kind.has_predictor else self.kind.predicts

    def head_parameters(self) -> list[nn.Parameter]:
        return [p for m in (self.head, self.vlm_head) if m is not None for p in m.parameters()]

    def guidance_parameters(self) -> list[nn.Parameter]:
        """The conditioner's parameters and the blocks' cross-attention branches: what VLM guidance learns."""
        xattn = [b.xattn for b in self.predictor.blocks if b.xattn is not None] if self.predictor is not None else []
        return [p for m in (self.conditioner, *xattn) if m is not None for p in m.parameters()]

    def body_parameters(self) -> list[nn.Parameter]:
        """The predictor's own parameters (without the guidance ones)."""
        guided = {id(p) for p in self.guidance_parameters()}
        return [p for p in self.predictor.parameters() if id(p) not in guided] if self.predictor is not None else []

    def predict_block(self, past: torch.Tensor, steps: int, guidance, actions=None, prefix=None) -> torch.Tensor:
        """Next `steps` latents [B, steps, P, D] from the context [B, tp, P, D] (`prefix`: Predictor.prefix's
        keys and values of the context's first steps, the same for every sample)."""
        if prefix is None:  # a kind of a plug-in's may predate `prefix` (shared_prefix gives it none)
            return self.kind.predict_block(self, past, steps, guidance, actions)
        return self.kind.predict_block(self, past, steps, guidance, actions, prefix=prefix)

    def guidance(self, batch: dict):
        if self.conditioner is None:
            return None
        return self.conditioner(batch_mean_guidance(batch, self.cfg.sources) if self.cfg.guidance_batch_mean else batch)

    def visual(self, latents: torch.Tensor) -> torch.Tensor:
        """The V-JEPA latents as the model may see them, in its view: zeros for a kind that does not see them."""
        return self.to_view(latents if self.kind.sees_latents else torch.zeros_like(latents))

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        """One window: observed past -> predicted future latents and the task output."""
        if self.vlm_head is not None:
            return self.task.vlm_outputs(self.vlm_head(batch))
        if self.task.blockwise:
            return self.rollout_teacher_forced(batch)
        past = self.visual(batch["past"])  # [B, tp, P, D] in the model's view
        future_hat = self.predict_block(past, self.layout.future_steps, self.guidance(batch)) if self.predicts else None
        out = {} if future_hat is None else {"future_hat": self.from_view(future_hat)}  # [B, tf, P, D]
        return {**out, **self.task.outputs(self, batch, past, future_hat)}

    def _actions(self, batch: dict, k: int, tp: int, tf: int):
        """Actions of block k's window (its context and its predicted steps), or None."""
        if self.layout.action_dim == 0:
            return None
        return batch["actions"][:, k * tf:k * tf + tp + tf]

    def rollout_teacher_forced(self, batch: dict) -> dict[str, torch.Tensor]:
        """Training for the rollout task: every block predicted from the true latents before it."""
        tp, tf = self.layout.past_steps, self.layout.future_steps
        seq = self.visual(torch.cat([batch["past"], batch["future"]], dim=1))  # [B, tp + n*tf, P, D]
        n = (seq.shape[1] - tp) // tf
        guidance = self.guidance(batch)
        preds = [self.predict_block(seq[:, k * tf:k * tf + tp], tf, guidance, self._actions(batch, k, tp, tf))
                 for k in range(n)]
        out = {"future_hat": self.from_view(torch.cat(preds, dim=1))}
        if self.training and self.cfg.rollout_weight and n > 1:  # the model fed its own blocks, with gradients
            out["future_rollout"] = self.recursive(batch, n)["future_hat"]
        return out

    def shared_prefix(self, batch: dict, steps: int):
        """The predictor's Prefix of the first `steps` context steps of a one-sample batch (its latents,
        actions and guidance): a rollout of many samples that share them passes it to `recursive`. None
        where nothing can be shared: a kind without a predictor or whose predict_block takes no `prefix`, the
        frames view, attention that is not causal."""
        if (self.predictor is None or self.layout is not self.data_layout or steps < 1 or self.predictor.attention != "causal"
                or "prefix" not in inspect.signature(self.kind.predict_block).parameters):
            return None
        actions = self._actions(batch, 0, self.layout.past_steps, self.layout.future_steps)
        return self.predictor.prefix(self.visual(batch["past"])[:, :steps], self.guidance(batch),
                                     None if actions is None else actions[:, :steps])

    @torch.no_grad()
    def rollout(self, batch: dict, blocks: int) -> dict[str, torch.Tensor]:
        """Recursive rollout (paper Eqs. 3-4): each predicted block becomes the next block's context."""
        return self.recursive(batch, blocks)

    def recursive(self, batch: dict, blocks: int, prefix=None) -> dict[str, torch.Tensor]:
        """rollout, with gradients where they are on (the rollout loss trains through it); `prefix`: the
        first block's shared context steps (`shared_prefix`)."""
        tp, tf = self.layout.past_steps, self.layout.future_steps
        ctx, guidance = self.visual(batch["past"]), self.guidance(batch)
        preds, per_block = [], []
        for k in range(blocks):
            block = self.predict_block(ctx, tf, guidance, self._actions(batch, k, tp, tf),
                                       prefix if k == 0 else None)  # [B, tf, P, D]
            per_block.append(self.task.block_outputs(self, batch, ctx, block))
            preds.append(block)
            ctx = torch.cat([ctx, block], dim=1)[:, -tp:]
        out = {"future_hat": self.from_view(torch.cat(preds, dim=1))}  # [B, blocks * tf, P, D]
        return {**out, **{k: torch.cat([o[k] for o in per_block], dim=1) for k in per_block[0]}} if per_block else out
