"""The training config: one dataclass you can print, saved inside every checkpoint, its fields grouped in
sections (data, model, guidance, head, optimisation, schedule, runtime).

In memory and in a run's records (config.json, checkpoints) a config is flat, `cfg.lr`, one name per
setting, as the CLI's flags are; a --config file (TOML, or JSON) may give the settings flat or in their
sections (`[guidance] conditioning = "film"`), and `str(cfg)` is sectioned (docs/train.md)."""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path

from thinkjepa_cache.formats.pipeline import pipeline_dir
from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.infra.toml_check import check_table, field_types, read_toml

from ..models.kinds import model_kind, renamed_kind

SOURCES = ("enc", "ar", "vision")  # vision: the stored vision-tower tokens (direct visual conditioning)
GUIDANCE_INITS = ("zero", "tanh-gate")
SELECT = ("best", "last")


SECTIONS = {  # every TrainConfig field in exactly one section (tests/train/test_config.py checks it)
    "data": ("store", "task", "sources", "layers", "enc_tokens", "drop_tokens", "traj_frame", "past_steps",
             "future_steps", "latent_view"),
    "model": ("model", "dim", "depth", "heads", "mlp_ratio", "attention", "rope", "rope_positions", "norm_eps",
              "drop_path", "dropout", "init", "predict_change", "standardise_actions", "action_form"),
    "guidance": ("conditioning", "cond_hidden", "guidance_init", "adapters", "signature", "layer_map", "shared_gate",
                 "guidance_batch_mean"),
    "head": ("contact_head", "head", "head_input", "head_detach"),
    "optimisation": ("latent_loss", "latent_weight", "rollout_weight", "task_weight", "lr", "guidance_lr", "head_lr", "weight_decay",
                     "clip", "batch_size", "grad_accum"),
    "schedule": ("epochs", "schedule", "warmup_steps", "step_every", "seed", "eval_split", "select",
                 "checkpoint_every", "log_every"),
    "runtime": ("device", "precision", "compile", "workers", "prefetch", "in_memory"),
}
SECTION_OF = {name: section for section, names in SECTIONS.items() for name in names}


def opt(default, help: str):
    """A config field with its help text: the dataclass is the one place for names, defaults and help,
    and `thinkjepa-train fit` derives its options from it (cli/fit.py)."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"help": help})
    return field(default=default, metadata={"help": help})


@dataclass
class TrainConfig:
    """Every setting of a run, saved as config.json in the run folder and inside
    every checkpoint; `fit --config` reads it back (or a TOML file of the same keys)."""

    store: str = opt("cache.zarr", "Stage-one store: a path or an fsspec URL (s3://, gs://, memory://).")
    task: str = opt("", "contact | trajectory | rollout, or a registered task (default: the store's task).")
    model: str = opt("jepa", "jepa | vlm-only (the guided predictor, V-JEPA input zeroed) | vlm-mlp | persistence.")
    conditioning: str = opt("film", "film | xattn | adaln | none (the V-JEPA predictor baseline).")
    sources: list[str] = opt(["enc", "ar"], "VLM streams: enc (prefill), ar (thinking tokens), enc,ar, or vision (alone).")
    layers: str = opt("all", "all | last | mid | comma list of stored layer numbers.")
    enc_tokens: int = opt(0, "Use only the first N prefill tokens (the release's trainer: 480); 0 = all.")
    drop_tokens: str = opt("", "think (the markers) | think-span (<think> through </think>) | token ids, left out of guidance.")
    traj_frame: str = opt("camera", "Trajectory target: camera (each frame's camera frame, the paper's) | world.")
    contact_head: str = opt("full", "full (observed + predicted latents) | observed (observed latents only).")
    head: str = opt("ours", "Trajectory head: ours | release (the release's cls_model: attention pooling per frame, a "
                            "residual per-frame MLP, one output per frame).")
    head_input: str = opt("all", "Trajectory head input: all (observed + predicted latents) | future (predicted only: v1).")
    head_detach: bool = opt(False, "Detach the predicted latents before the head (v1): the task loss trains the head only.")
    past_steps: int = opt(0, "Context latent steps (0 = all stored); a step is one tubelet.")
    future_steps: int = opt(0, "Predicted latent steps per block (0 = all stored; rollout: = past).")
    dim: int = opt(0, "Predictor width (0 = auto: 384 for V-JEPA L-size latents, 64 for tiny stores).")
    depth: int = opt(0, "Predictor depth (0 = auto: 12, or 4 for tiny stores).")
    heads: int = opt(0, "Predictor heads (0 = auto: 6, or 4 for tiny stores).")
    mlp_ratio: float = opt(4.0, "Predictor MLP width / dim.")
    attention: str = opt("causal", "causal (frame-block-causal, masked blocks skipped) | full (bidirectional over context "
                                   "+ queries, the release) | causal-mask (causal through a dense mask: the reference).")
    rope: str = opt("axial", "Rotary layout: axial (a channel pair per frequency) | vjepa2 (V-JEPA 2's tiled frequencies, "
                             "the release's).")
    rope_positions: str = opt("grid", "Rotary coordinates of token p of step t (P tokens a step): grid (t, row, col) | flat-v1 "
                                      "(t // P, t % P, p), (0, t, p) while t < P | flat-v2 (t, p, 0), the release's v1 and v2.")
    latent_view: str = opt("tubelet", "tubelet (a step is one tubelet's P tokens) | frames (each tubelet's P tokens as "
                                      "frames_per_step frames of P/frames_per_step tokens: the release's [frames, 128] view).")
    norm_eps: float = opt(1e-5, "LayerNorm eps of the predictor's blocks and output norm (the release: 1e-6).")
    drop_path: float = opt(0.0, "Stochastic depth of the last predictor block, linspace from 0 (the release: 0.1).")
    init: str = opt("torch", "Predictor init: torch (PyTorch's defaults) | release (trunc-normal 0.02, residual "
                             "projections scaled by 1/sqrt(2(i+1)), zero mask token).")
    predict_change: bool = opt(False, "Predict the change from the last context latent: each predicted step is that latent "
                                      "plus the predictor's output, whose last layer starts at zero, so the untrained model "
                                      "is persistence (not the paper's; docs/planning.md).")
    standardise_actions: bool = opt(False, "Standardise the actions with the train split's per-dimension mean and std "
                                           "before the predictor embeds them (DINO-WM's); the statistics are kept in "
                                           "the checkpoint, so a planner's candidates are standardised alike.")
    action_form: str = opt("add", "How a step's action enters the predictor (models/actions.py): add (to each of its "
                                  "tokens) | token (one action token per step, V-JEPA 2-AC's) | adaln (per-step "
                                  "adaLN-Zero modulation of every block, DiT's).")
    cond_hidden: int = opt(0, "Hidden width of the per-block FiLM/adaLN MLP (0 = auto: 512 at dim 384, else 2 dim).")
    guidance_init: str = opt("zero", "zero (zero-initialised output layers) | tanh-gate (the release's tanh(g), g = 0).")
    adapters: str = opt("shared", "VLM projections: shared (one for both streams) | separate (one per stream, the release's).")
    signature: str = opt("streams", "FiLM/adaLN signature: streams ([o] with one stream) | four ([o, n, |o-n|, o*n] always, "
                                    "a missing stream as zeros: the release's).")
    layer_map: str = opt("pyramid", "VLM level per predictor block: pyramid (round(i (L-1) / (depth-1))) | index (block i "
                                    "reads level i, later blocks a constant: release v1).")
    shared_gate: bool = opt(False, "tanh-gate: one gate per block for gamma and beta (the release's) instead of one each.")
    guidance_batch_mean: bool = opt(False, "Average the VLM features over the batch, one FiLM for all samples: release v1's "
                                           "behaviour, a bug kept only to reproduce v1's numbers (docs/release.md).")
    dropout: float = opt(0.0, "Dropout in the predictor's attention, after its projections and in its MLP.")
    latent_loss: str = opt("mse", "mse | l1")
    latent_weight: float = opt(1.0, "Weight of the latent loss.")
    rollout_weight: float = opt(0.0, "Rollout task: also the latent loss of the recursive rollout, each block predicted "
                                     "from the model's own earlier blocks (V-JEPA 2-AC's auto_steps), at this weight; "
                                     "0 = teacher forcing only.")
    task_weight: float = opt(1.0, "Weight of the task loss.")
    epochs: int = opt(20, "Epochs.")
    batch_size: int = opt(8, "Samples per step.")
    lr: float = opt(1e-4, "Predictor learning rate.")
    guidance_lr: float = opt(0.0, "Guidance (conditioning) learning rate; 0 = --lr.")
    head_lr: float = opt(1e-3, "Task head learning rate.")
    weight_decay: float = opt(1e-4, "AdamW weight decay.")
    schedule: str = opt("cosine", "cosine | step | constant, after linear warmup; release: no warmup, predictor lr "
                                  "constant, head lr x0.1 at epochs E/3 and 2E/3.")
    warmup_steps: int = opt(0, "Linear warmup steps (0 = 5% of all steps).")
    step_every: int = opt(0, "Step schedule: decay 10x every N steps (0 = a third of all steps).")
    clip: float = opt(1.0, "Gradient-norm clipping (0 = off).")
    seed: int = opt(0, "Seed of initialisation and epoch order.")
    device: str = opt("auto", "auto | cpu | cuda[:N]")
    precision: str = opt("auto", "auto (bf16 autocast on CUDA; on CPU bf16 for predictors >= 256 wide where the CPU has "
                                 "native bf16, else fp32: docs/benchmarks.md) | fp32 | bf16 | fp16 (CUDA only, with a "
                                 "gradient scaler). A run records what auto resolved to.")
    grad_accum: int = opt(1, "Micro-batches of --batch-size per optimiser step (gradients accumulated, weighted by samples).")
    compile: bool = opt(False, "torch.compile the predictor (off by default: it gave nothing on CPU, docs/benchmarks.md).")
    workers: int = opt(0, "DataLoader worker processes.")
    prefetch: int = opt(2, "Batches prefetched per DataLoader worker.")
    in_memory: bool = opt(False, "Hold the training split in host memory (read once; pinned batches on CUDA); "
                                 "refused when it does not fit.")
    eval_split: str = opt("val", "Split evaluated each epoch (and used for best-checkpoint selection).")
    select: str = opt("best", "best (val metric, ties by val loss) | last: the checkpoint eval uses.")
    checkpoint_every: int = opt(0, "Also checkpoint every N steps within an epoch (0 = at epoch ends).")
    log_every: int = opt(10, "Log a training row every N steps.")

    def validate(self) -> "TrainConfig":
        """Refuse a value no run can have (a UserError naming the flag). The names registries own are
        theirs to check (models.world.check_registered: --task, --conditioning), since your own register there."""
        def need(ok: bool, msg: str):
            if not ok:
                raise UserError(msg)

        model_kind(self).check(self)  # an unknown --model, and what the kind cannot have
        need(bool(self.sources) and all(s in SOURCES for s in self.sources) and len(set(self.sources)) == len(self.sources)
             and ("vision" not in self.sources or self.sources == ["vision"]),
             f"--sources must be enc, ar, enc,ar or vision (alone), got {','.join(self.sources)!r}")
        need(self.contact_head in ("full", "observed"), f"--contact-head must be full or observed, got {self.contact_head!r}")
        need(self.guidance_init in GUIDANCE_INITS, f"--guidance-init must be zero or tanh-gate, got {self.guidance_init!r}")
        need(self.traj_frame in ("camera", "world"), f"--traj-frame must be camera or world, got {self.traj_frame!r}")
        need(self.attention in ("causal", "full", "causal-mask"),
             f"--attention must be causal, full or causal-mask, got {self.attention!r}")
        from ..models.actions import ACTION_FORMS  # lazy: brings torch, which reading a config does not need

        need(self.action_form in ACTION_FORMS, f"--action-form must be one of {', '.join(ACTION_FORMS)}, got {self.action_form!r}")
        for name, allowed in (("rope", ("axial", "vjepa2")), ("rope_positions", ("grid", "flat-v1", "flat-v2")),
                              ("latent_view", ("tubelet", "frames")), ("init", ("torch", "release")),
                              ("adapters", ("shared", "separate")), ("signature", ("streams", "four")),
                              ("layer_map", ("pyramid", "index")), ("head", ("ours", "release")),
                              ("head_input", ("all", "future"))):
            value = getattr(self, name)
            need(value in allowed, f"--{name.replace('_', '-')} must be {' or '.join(allowed)}, got {value!r}")
        need(not (self.adapters == "separate" and "vision" in self.sources),
             "--adapters separate projects the enc and ar streams; --sources vision needs --adapters shared")
        need(0.0 <= self.drop_path < 1.0 and 0.0 <= self.dropout < 1.0, "--dropout and --drop-path must be in [0, 1)")
        need(self.norm_eps > 0, f"--norm-eps must be > 0, got {self.norm_eps}")
        need(self.enc_tokens >= 0, f"--enc-tokens must be >= 0 (0 = all), got {self.enc_tokens}")
        need(self.select in SELECT, f"--select must be best or last, got {self.select!r}")
        need(self.lr > 0 and self.head_lr > 0 and self.guidance_lr >= 0,
             "--lr and --head-lr must be > 0 and --guidance-lr >= 0 (0 = --lr)")
        need(self.latent_loss in ("mse", "l1"), f"--latent-loss must be mse or l1, got {self.latent_loss!r}")
        need(self.rollout_weight >= 0, f"--rollout-weight must be >= 0, got {self.rollout_weight}")
        need(self.schedule in ("cosine", "step", "constant", "release"),
             f"--schedule must be cosine, step, constant or release, got {self.schedule!r}")
        need(self.epochs >= 1 and self.batch_size >= 1, "--epochs and --batch-size must be at least 1")
        need(self.precision in ("auto", "fp32", "bf16", "fp16"), f"--precision must be auto, fp32, bf16 or fp16, got {self.precision!r}")
        need(self.grad_accum >= 1, f"--grad-accum must be at least 1, got {self.grad_accum}")
        need(min(self.dim, self.depth, self.heads) >= 0,
             f"--dim, --depth and --heads must be >= 0 (0 = auto), got {self.dim}, {self.depth}, {self.heads}")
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

    def section(self, name: str) -> dict:
        """One section's settings, e.g. cfg.section("guidance")."""
        return {k: getattr(self, k) for k in SECTIONS[name]}

    def to_sections(self) -> dict[str, dict]:
        """The settings by section: what `str(cfg)` prints and a sectioned --config file holds."""
        return {name: self.section(name) for name in SECTIONS}

    @classmethod
    def defaults(cls) -> dict:
        return cls().to_dict()

    @classmethod
    def from_file(cls, path) -> dict:
        """The settings in a TOML file of TrainConfig keys, a run folder's config.json (its "config"
        object), or a shipped profile by name (release-v1 = pipelines/profiles/release-v1.toml); an
        unknown key or a value of the wrong type is a UserError naming both."""
        path = resolve_profile(path)
        if path.suffix != ".json":
            return check_values(flatten(read_toml(path, "--config file"), str(path)), str(path))
        try:
            raw = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise UserError(f"--config {path}: cannot read it ({type(e).__name__}: {e})") from None
        return check_values(flatten(raw.get("config", raw), str(path)), str(path))

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UserError(f"checkpoint config has unknown keys {unknown}: written by a newer thinkjepa?")
        if "guidance_init" not in d:  # saved before guidance_init: tanh gates, world-frame targets, vlm-only = MLP
            d = {**d, "guidance_init": "tanh-gate", "traj_frame": "world", "model": renamed_kind(d.get("model", "jepa"))}
        return cls(**d)

    def __str__(self) -> str:
        return json.dumps(self.to_sections(), indent=1)


def profile_dir() -> Path:
    """The shipped run profiles (pipelines/profiles/, packaged with the pipelines)."""
    return Path(str(pipeline_dir())) / "profiles"


def resolve_profile(config) -> Path:
    """A settings file's path, or a shipped profile's name -> its file."""
    path = Path(config)
    if path.exists() or path.suffix in (".toml", ".json"):
        return path
    shipped = profile_dir() / f"{path.name}.toml"
    if shipped.is_file():
        return shipped
    names = ", ".join(sorted(p.stem for p in profile_dir().glob("*.toml")))
    raise UserError(f"--config {config}: no such file, and not a shipped profile ({names})")


def flatten(values: dict, where: str) -> dict:
    """Settings given flat, in their sections ({"guidance": {"conditioning": ...}}), or both, as one flat
    dict; a setting in a section it does not belong to is a UserError naming its own."""
    flat = {k: v for k, v in values.items() if not (k in SECTIONS and isinstance(v, dict))}
    for section, table in values.items():
        if section not in SECTIONS or not isinstance(table, dict):
            continue
        for k, v in table.items():
            if SECTION_OF.get(k, section) != section:
                raise UserError(f"{where}: [{section}] has no setting '{k}' (it belongs in [{SECTION_OF[k]}])")
            if k in flat:
                raise UserError(f"{where}: '{k}' is given twice (flat and in [{section}])")
            flat[k] = v
    return flat


def check_values(values: dict, where: str, section: str = "") -> dict:
    """values, checked against TrainConfig's fields and types by the one TOML validator (ints pass as
    floats; a list field also takes a comma string, as a flag gives it)."""
    types = field_types(TrainConfig)
    values = {k: [x.strip() for x in v.split(",") if x.strip()] if isinstance(v, str) and typing.get_origin(types.get(k)) is list
              else v for k, v in values.items()}
    return check_table(values, types, where, section)
