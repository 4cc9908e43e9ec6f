"""The training config: one flat dataclass you can print, saved inside every checkpoint."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from thinkjepa_cache.errors import UserError

TASKS = ("contact", "trajectory", "rollout")
CONDITIONING = ("film", "xattn", "adaln", "none")
MODELS = ("jepa", "vlm-only", "vlm-mlp", "persistence")
PREDICTOR_MODELS = ("jepa", "vlm-only")  # the models with a latent predictor (and guidance)
SOURCES = ("enc", "ar", "vision")  # vision: the stored vision-tower tokens (direct visual conditioning)
GUIDANCE_INITS = ("zero", "tanh-gate")
SELECT = ("best", "last")


@dataclass
class TrainConfig:
    store: str = "cache.zarr"
    task: str = ""  # "" = the store's dataset default (contact for Physion, trajectory for EgoDex/EgoExo4D, ...)
    model: str = "jepa"  # jepa | vlm-only (jepa with the V-JEPA input zeroed) | vlm-mlp (MLP on VLM means) | persistence
    conditioning: str = "film"  # film | xattn | adaln | none (the V-JEPA predictor baseline)
    sources: list[str] = field(default_factory=lambda: ["enc", "ar"])
    layers: str = "all"  # all | last | mid | comma list of stored layer numbers
    enc_tokens: int = 0  # use only the first N prefill tokens per sample (the release's trainer: 480); 0 = all
    drop_tokens: str = ""  # "" | think (markers) | think-span (the whole thinking span) | token ids: left out of guidance
    traj_frame: str = "camera"  # camera (each frame's camera frame: the paper's ADE/FDE/Acc) | world
    contact_head: str = "full"  # full (observed + predicted latents) | observed (observed latents only)
    past_steps: int = 0  # latent steps of context (0 = all stored past); a step is one tubelet
    future_steps: int = 0  # latent steps predicted per block (0 = all stored future)
    # predictor (0 = auto: the paper's 384/12/6 for V-JEPA L-size latents, smaller for tiny stores)
    dim: int = 0
    depth: int = 0
    heads: int = 0
    mlp_ratio: float = 4.0
    attention: str = "causal"  # causal (frame-block-causal) | full (bidirectional over context + queries, the release)
    cond_hidden: int = 0  # hidden width of the per-block FiLM/adaLN MLP (0 = auto: 512 at dim 384)
    guidance_init: str = "zero"  # zero (zero-initialised output layers) | tanh-gate (the release's tanh(g), g = 0)
    dropout: float = 0.0
    # losses
    latent_loss: str = "mse"  # mse | l1
    latent_weight: float = 1.0
    task_weight: float = 1.0
    # optimisation
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-4  # predictor
    guidance_lr: float = 0.0  # conditioning (FiLM/adaLN MLPs, cross-attention, signature); 0 = --lr
    head_lr: float = 1e-3
    weight_decay: float = 1e-4
    schedule: str = "cosine"  # cosine | step | constant
    warmup_steps: int = 0  # 0 = 5% of all steps
    step_every: int = 0  # step schedule: decay by 10x every this many steps (0 = a third of all steps)
    clip: float = 1.0
    seed: int = 0
    device: str = "auto"
    workers: int = 0  # DataLoader worker processes
    prefetch: int = 2
    eval_split: str = "val"
    select: str = "best"  # best (by the task's val metric, ties by val loss) | last: the checkpoint eval uses
    checkpoint_every: int = 0  # also checkpoint every N steps within an epoch (0 = at epoch ends only)
    log_every: int = 10

    def validate(self) -> "TrainConfig":
        def need(ok: bool, msg: str):
            if not ok:
                raise UserError(msg)

        need(self.task in TASKS or self.task == "", f"--task must be one of {', '.join(TASKS)}, got {self.task!r}")
        need(self.model in MODELS, f"--model must be one of {', '.join(MODELS)}, got {self.model!r}")
        need(not (self.model == "vlm-only" and self.conditioning == "none"),
             "--model vlm-only reads the VLM only through guidance: pick --conditioning film, adaln or xattn")
        need(self.conditioning in CONDITIONING, f"--conditioning must be one of {', '.join(CONDITIONING)}, got {self.conditioning!r}")
        need(bool(self.sources) and all(s in SOURCES for s in self.sources) and len(set(self.sources)) == len(self.sources)
             and ("vision" not in self.sources or self.sources == ["vision"]),
             f"--sources must be enc, ar, enc,ar or vision (alone), got {','.join(self.sources)!r}")
        need(self.contact_head in ("full", "observed"), f"--contact-head must be full or observed, got {self.contact_head!r}")
        need(self.guidance_init in GUIDANCE_INITS, f"--guidance-init must be zero or tanh-gate, got {self.guidance_init!r}")
        need(self.traj_frame in ("camera", "world"), f"--traj-frame must be camera or world, got {self.traj_frame!r}")
        need(self.attention in ("causal", "full"), f"--attention must be causal or full, got {self.attention!r}")
        need(self.enc_tokens >= 0, f"--enc-tokens must be >= 0 (0 = all), got {self.enc_tokens}")
        need(self.select in SELECT, f"--select must be best or last, got {self.select!r}")
        need(self.lr > 0 and self.head_lr > 0 and self.guidance_lr >= 0,
             "--lr and --head-lr must be > 0 and --guidance-lr >= 0 (0 = --lr)")
        need(self.latent_loss in ("mse", "l1"), f"--latent-loss must be mse or l1, got {self.latent_loss!r}")
        need(self.schedule in ("cosine", "step", "constant"), f"--schedule must be cosine, step or constant, got {self.schedule!r}")
        need(self.epochs >= 1 and self.batch_size >= 1, "--epochs and --batch-size must be at least 1")
        need(self.past_steps >= 0 and self.future_steps >= 0, "--past-steps and --future-steps must be >= 0")
        if self.layers not in ("all", "last", "mid"):
            try:
                [int(x) for x in self.layers.split(",")]
            except ValueError:
                raise UserError(f"--layers must be all, last, mid or a comma list of layer numbers, got {self.layers!r}") from None
        if self.drop_tokens not in ("", "think", "think-span"):
            try:
                [int(x) for x in self.drop_tokens.split(",")]
            except ValueError:
                raise UserError(f"--drop-tokens must be think, think-span or a comma list of token ids, got {self.drop_tokens!r}") from None
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UserError(f"checkpoint config has unknown keys {unknown}: written by a newer thinkjepa?")
        if "guidance_init" not in d:  # saved before guidance_init: tanh gates, world-frame targets, vlm-only = MLP
            d = {**d, "guidance_init": "tanh-gate", "traj_frame": "world",
                 "model": "vlm-mlp" if d.get("model") == "vlm-only" else d.get("model", "jepa")}
        return cls(**d)

    def __str__(self) -> str:
        return json.dumps(self.to_dict(), indent=1)
