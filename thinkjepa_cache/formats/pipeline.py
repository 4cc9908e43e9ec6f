"""Pipeline configs (one TOML per dataset): load, validate strictly, resolve by dataset name.

An unknown key or a wrong type is a UserError naming the file and the key. The resolved config is
written into every store, so a build can tell whether a store was made by the same pipeline.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from ..infra.errors import UserError
from ..infra.toml_check import check_sections, check_table, field_types, read_toml
from ..simulate.options import SimOptions as SimulateSection  # [simulate]: the simulator's own options

PAPER_VJEPA = "facebook/vjepa2-vitl-fpc64-256"
PAPER_VLM = "Qwen/Qwen3-VL-2B-Thinking"
PAPER_LAYERS = [0, 4, 8, 12, 16, 20, 24, 27]


@dataclass
class DatasetSection:
    """Which adapter reads the data, where it lives by default, and what task it serves."""

    name: str = ""
    adapter: str = "physion"
    data_dir: str = ""  # default --root; env THINKJEPA_DATA_<NAME> overrides
    task: str = "contact"
    default_models: str = "paper"  # paper | tiny | DIR
    simulate_if_missing: bool = False  # physion-sim: make the default dataset on first use
    source: str = ""  # where to get the data, shown when the folder is missing
    targets: list[str] = field(default_factory=list)  # videos: numeric labels-table columns stored as targets/<name>
    unlabelled: bool = False  # videos: a clip with no label stores -1 (predict --videos; never trained on)
    camera: str = ""  # lerobot: the video key read (default: the dataset's first)
    action_key: str = "action"  # lerobot: the frame column stored as targets/actions
    state_key: str = "observation.state"  # lerobot: stored as targets/state ("" = none)
    action_dim: int = 0  # lerobot: filled from meta/info.json when the store is built
    state_dim: int = 0


@dataclass
class SamplingSection:
    """Dual-temporal sampling: dense V-JEPA windows around the observation boundary, uniform VLM frames.

    mode "window": boundary b = floor(N * observation_ratio) (or observed_frames); the dense past window
    is the past_frames frames ending at b (stride dense_stride), the future window the future_frames
    frames from b on. mode "episode": clip_frames = past_frames + future_frames indices spread uniformly
    (paper Eq. 1) over the whole episode; the first past_frames are observed.
    """

    mode: str = "window"
    observation_ratio: float = 0.5
    observed_frames: int = 0  # > 0 overrides observation_ratio
    past_frames: int = 32
    future_frames: int = 32
    dense_stride: int = 1  # LeRobot windows: the frame skip (one sampled frame every k steps, its k actions)
    vlm_frames: int = 16  # N_u, drawn only from observed frames
    window_stride: int = 0  # LeRobot windows: a new window every this many frames; 0 = back to back, no overlap


@dataclass
class VJEPASection:
    """V-JEPA 2 encoder: hub id or folder, and the batch of clips per forward.

    repeat_frames > 1 feeds every sampled frame that many times (V-JEPA 2-AC's way of encoding single
    frames with a 2-frame tubelet: BAIR's 5-frame blocks become 5 latent steps with repeat 2).
    """

    model: str = PAPER_VJEPA
    batch_size: int = 4
    repeat_frames: int = 1
    future_block_frames: int = 0  # encode the future window in forwards of this many frames (a rollout block
    # each, so no block's latents see a later block); 0 = the whole future window in one forward


@dataclass
class VLMSection:
    """Qwen3-VL thinker: model, pyramid layers, prompt, greedy generation, token budget, frame size."""

    model: str = PAPER_VLM
    layers: list[int] = field(default_factory=lambda: list(PAPER_LAYERS))
    prompt: str = "Describe this video."
    max_new_tokens: int = 16
    max_enc_tokens: int = 1536  # padded length of vlm/enc; a longer prefill is a recorded failure
    frame_size: int = 256  # frames are resized to this square before Qwen's own resize rule
    min_pixels: int = 4096  # Qwen3-VL video processor size.shortest_edge
    max_pixels: int = 25165824  # Qwen3-VL video processor size.longest_edge
    batch_size: int = 2
    prompt_context: str = ""  # a key of the manifest's `extra` appended to the prompt per sample ("description")
    keep_vision: bool = False  # also store the vision tower's merged tokens and deepstack features
    deepstack: bool = True  # false: run the VLM without its deepstack injection (the paper's "drop deepstack")


@dataclass
class StoreSection:
    """Store layout: dtype of features, samples per shard (one writer owns a shard), compression level,
    and whether the VLM tokens are kept (cross-attention needs them; FiLM/adaLN read only the means)."""

    dtype: str = "bfloat16"  # bfloat16 | float16 | float32
    shard_samples: int = 8
    clevel: int = 3
    keep_tokens: bool = True  # false: vlm/enc and vlm/ar are not stored (about 50 MB per sample at paper size)
    compress_features: bool = False  # zstd on the bf16 features: fewer bytes, slower reads (docs/benchmarks.md)


@dataclass
class SplitSection:
    """Deterministic, stratified train/val/test split ratios used by `thinkjepa-cache manifest`.

    method "" is the dataset's own (stratified, by group, or preset); "release-v1" and "release-v2" are
    the public release's EgoDex splits (docs/release.md): `train` of the samples go to train, the rest
    to test, shuffled with Python's random.Random(seed) (the release: seed 42, train 0.9); release-v2
    keeps `subset` samples (0: all; the release: 2000) dealt round-robin over the task groups."""

    train: float = 0.625
    val: float = 0.125
    test: float = 0.25
    seed: int = 0
    method: str = ""
    subset: int = 0


@dataclass
class Pipeline:
    """A fully resolved pipeline config."""

    dataset: DatasetSection = field(default_factory=DatasetSection)
    sampling: SamplingSection = field(default_factory=SamplingSection)
    vjepa: VJEPASection = field(default_factory=VJEPASection)
    vlm: VLMSection = field(default_factory=VLMSection)
    store: StoreSection = field(default_factory=StoreSection)
    split: SplitSection = field(default_factory=SplitSection)
    simulate: SimulateSection = field(default_factory=SimulateSection)
    source_file: str = ""

    def to_dict(self) -> dict[str, Any]:
        """The config as plain data (what the store records), without the file it came from."""
        d = dataclasses.asdict(self)
        d.pop("source_file")
        return d

    def default_root(self) -> Path:
        """Where the data is expected: env THINKJEPA_DATA_<NAME>, else the pipeline's data_dir."""
        return Path(os.environ.get(self.root_env_var()) or self.dataset.data_dir or f"data/{self.dataset.name}")

    def root_env_var(self) -> str:
        return "THINKJEPA_DATA_" + self.dataset.name.upper().replace("-", "_")


def _build_section(cls, data: Any, section: str, file: str):
    return cls(**check_table(data, field_types(cls), file, section))


def validate(p: Pipeline, file: str) -> Pipeline:
    """Cross-field checks that a type check cannot make."""
    s = p.sampling
    if s.mode not in ("window", "episode"):
        raise UserError(f"{file}: 'sampling.mode' must be 'window' or 'episode', got {s.mode!r}")
    if not 0.0 < s.observation_ratio < 1.0:
        raise UserError(f"{file}: 'sampling.observation_ratio' must be in (0, 1), got {s.observation_ratio}")
    for key in ("past_frames", "future_frames", "dense_stride", "vlm_frames"):
        if getattr(s, key) < 1:
            raise UserError(f"{file}: 'sampling.{key}' must be >= 1")
    if s.window_stride < 0:
        raise UserError(f"{file}: 'sampling.window_stride' must be >= 1, or 0 (windows back to back)")
    fb = p.vjepa.future_block_frames
    if fb < 0 or (fb and (s.future_frames % fb or fb * p.vjepa.repeat_frames % 2)):
        raise UserError(f"{file}: 'vjepa.future_block_frames' ({fb}) must divide sampling.future_frames "
                        f"({s.future_frames}) into blocks of whole tubelets (times repeat_frames, even), or be 0")
    if p.vjepa.repeat_frames not in (1, 2):
        raise UserError(f"{file}: 'vjepa.repeat_frames' must be 1 or 2 (the tubelet), got {p.vjepa.repeat_frames}")
    for key in ("past_frames", "future_frames"):
        if getattr(s, key) * p.vjepa.repeat_frames % 2:
            raise UserError(f"{file}: 'sampling.{key}' must be even (V-JEPA tubelets are 2 frames), "
                            "or set vjepa.repeat_frames = 2")
    if s.vlm_frames < 2:
        raise UserError(f"{file}: 'sampling.vlm_frames' must be >= 2 (Eq. 1 needs two frames; Qwen's temporal patch is 2)")
    v = p.vlm
    if not v.layers or len(set(v.layers)) != len(v.layers) or min(v.layers) < 0:
        raise UserError(f"{file}: 'vlm.layers' must be distinct non-negative decoder layer indices, got {v.layers}")
    if v.max_new_tokens < 2 or v.max_enc_tokens < 1:
        raise UserError(f"{file}: 'vlm.max_new_tokens' must be >= 2 (its last token is never fed back, so 1 keeps no "
                        "thinking state) and 'vlm.max_enc_tokens' >= 1")
    if p.store.dtype not in ("bfloat16", "float16", "float32"):
        raise UserError(f"{file}: 'store.dtype' must be bfloat16, float16 or float32, got {p.store.dtype!r}")
    if p.store.shard_samples < 1:
        raise UserError(f"{file}: 'store.shard_samples' must be >= 1")
    if not 0 <= p.store.clevel <= 9:  # Blosc's zstd levels; checked here, before any store is made
        raise UserError(f"{file}: 'store.clevel' must be 0..9 (Blosc compression level), got {p.store.clevel}")
    for key in ("frame_size", "min_pixels", "max_pixels", "batch_size"):
        if getattr(v, key) < 1:
            raise UserError(f"{file}: 'vlm.{key}' must be >= 1, got {getattr(v, key)}")
    if v.min_pixels > v.max_pixels:
        raise UserError(f"{file}: 'vlm.min_pixels' ({v.min_pixels}) must be <= 'vlm.max_pixels' ({v.max_pixels})")
    if p.vjepa.batch_size < 1:
        raise UserError(f"{file}: 'vjepa.batch_size' must be >= 1, got {p.vjepa.batch_size}")
    check_split_ratios({"train": p.split.train, "val": p.split.val, "test": p.split.test}, f"{file}: ")
    if p.split.method not in ("", "release-v1", "release-v2"):
        raise UserError(f"{file}: 'split.method' must be release-v1 or release-v2 (or left out: the dataset's own split), "
                        f"got {p.split.method!r}")
    if p.split.method and not 0 < p.split.train < 1:
        raise UserError(f"{file}: 'split.method' {p.split.method} needs 0 < split.train < 1 (the train share), got {p.split.train}")
    if p.split.subset < 0:
        raise UserError(f"{file}: 'split.subset' must be >= 0 (0 = all samples), got {p.split.subset}")
    return p


def check_split_ratios(ratios: dict[str, float], where: str = "") -> dict[str, float]:
    """train/val/test ratios must be >= 0 and sum to 1; `where` prefixes the error (the pipeline file)."""
    if min(ratios.values()) < 0 or abs(sum(ratios.values()) - 1.0) > 1e-6:
        raise UserError(f"{where}split ratios must be >= 0 and sum to 1, got "
                        f"{ratios['train']}/{ratios['val']}/{ratios['test']} (train/val/test)")
    return ratios


def load_pipeline_file(path: Path) -> Pipeline:
    """Parse and validate one pipeline TOML."""
    file = str(path)
    raw = read_toml(path, "pipeline file")
    hints = typing.get_type_hints(Pipeline)
    check_sections(raw, [f.name for f in dataclasses.fields(Pipeline) if f.name != "source_file"], file)
    p = Pipeline(**{key: _build_section(hints[key], value, key, file) for key, value in raw.items()}, source_file=file)
    if not p.dataset.name:
        raise UserError(f"{file}: 'dataset.name' is required")
    return validate(p, file)


def pipeline_from_dict(raw: dict, where: str = "store") -> Pipeline:
    """A Pipeline from its recorded plain data (a store's build.pipeline); keys it lacks take defaults."""
    hints = typing.get_type_hints(Pipeline)
    kwargs = {k: _build_section(hints[k], v, k, where) for k, v in raw.items() if k in hints and k != "source_file"}
    return Pipeline(**kwargs)


def pipeline_dir():
    """The shipped pipelines: `thinkjepa_cache.pipelines` in a wheel, the repo's pipelines/ in a checkout.

    A wheel maps the top-level pipelines/ folder into the package (pyproject package-dir); an editable
    install or a source checkout has no such package, and reads the folder beside the package instead.
    """
    try:
        return resources.files("thinkjepa_cache.pipelines")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "pipelines"
