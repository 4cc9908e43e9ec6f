"""The store's schema: every array's per-sample shape, dtypes and dimension names, as a pure function
of the model dimensions, the sampling and the dataset adapter's targets.

The writer (build), the synthetic store, the trainer's requirements and `verify` all derive from
`store_schema`; the result is written into the store's attributes, so a reader checks a store against
the schema it was built with. Format history and migration: docs/store.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

FORMAT = "thinkjepa-store"
FORMAT_VERSION = 2  # v2: guidance means, optional tokens, dimension_names, core dtypes only (strings in tables/)
SMALL_BYTES = 4096  # per-sample arrays smaller than this get one chunk per shard instead of one per sample


@dataclass(frozen=True)
class ArraySpec:
    """One per-sample array: its per-sample shape and dimension names, stored and logical dtype."""

    name: str
    shape: tuple[int, ...]
    dtype: str  # numpy dtype on disk: Zarr v3 core types only ("uint16" holds bf16 bits)
    dims: tuple[str, ...] = ()  # per-sample axes; the array's dimension_names are ("sample", *dims)
    logical_dtype: str = ""
    compress: bool = True
    pad: int | float = 0  # value of positions past a sample's length (token ids: -1)

    def __post_init__(self):
        if len(self.dims) != len(self.shape):
            raise ValueError(f"{self.name}: {len(self.shape)} axes but dimension names {self.dims}")

    @property
    def dimension_names(self) -> tuple[str, ...]:
        return ("sample", *self.dims)

    def to_json(self) -> dict:
        return {"shape": list(self.shape), "dtype": self.dtype, "dims": list(self.dims),
                "logical_dtype": self.logical_dtype, "compress": self.compress, "pad": self.pad}

    @classmethod
    def from_json(cls, name: str, d: dict) -> "ArraySpec":
        return cls(name, tuple(d["shape"]), d["dtype"], tuple(d["dims"]), d.get("logical_dtype", ""),
                   d.get("compress", True), d.get("pad", 0))


@dataclass(frozen=True)
class TargetSpec:
    """One dataset target under targets/: per-sample shape, dtype and dimension names."""

    shape: tuple[int, ...]
    dtype: str
    dims: tuple[str, ...]


@dataclass(frozen=True)
class StoreDims:
    """Everything the schema depends on."""

    past_steps: int  # V-JEPA tubelet steps of the observed window
    future_steps: int
    patches: int
    dim: int  # V-JEPA width
    layers: int  # stored VLM layers
    vlm_dim: int
    enc_tokens: int  # S_max: padded prefill length
    ar_tokens: int  # A_max: fed-back generated tokens
    past_frames: int  # dense frames
    future_frames: int
    vlm_frames: int
    logical_dtype: str = "bfloat16"
    keep_tokens: bool = True  # false: only the per-layer means (FiLM/adaLN), no vlm/enc, vlm/ar
    span_means: bool = True  # also the means with the thinking span left out (needs the think ids)
    vision: tuple[int, int] | None = None  # (S_vis, deepstack levels) with vlm.keep_vision
    targets: dict[str, TargetSpec] = field(default_factory=dict)
    # dense bf16 activations (latents, vision tokens) compress about 1.5x and then read at 0.76 of the raw
    # rate (benchmarks/loader_throughput.py, docs/benchmarks.md), so they are stored raw by default;
    # the padded token arrays are always compressed: their zero tails cost nothing that way
    compress_features: bool = False

    def to_json(self) -> dict:
        return asdict(self)


def storage_dtype(logical: str) -> str:
    return {"bfloat16": "uint16", "float16": "float16", "float32": "float32"}[logical]


def store_schema(d: StoreDims) -> list[ArraySpec]:
    """Every array of a v2 store (token arrays only with keep_tokens)."""
    sd, lg = storage_dtype(d.logical_dtype), d.logical_dtype
    feat = dict(logical_dtype=lg, compress=d.compress_features)
    padded = dict(logical_dtype=lg, compress=True)
    specs = [
        ArraySpec("vjepa/past", (d.past_steps, d.patches, d.dim), sd, ("past_step", "patch", "dim"), **feat),
        ArraySpec("vjepa/future", (d.future_steps, d.patches, d.dim), sd, ("future_step", "patch", "dim"), **feat),
    ]
    if d.keep_tokens:
        specs += [ArraySpec("vlm/enc", (d.layers, d.enc_tokens, d.vlm_dim), sd, ("layer", "enc_token", "vlm_dim"), **padded),
                  ArraySpec("vlm/ar", (d.layers, d.ar_tokens, d.vlm_dim), sd, ("layer", "ar_token", "vlm_dim"), **padded)]
    for s in ("enc", "ar"):
        specs += [ArraySpec(f"vlm/{s}_len", (), "int32"),
                  ArraySpec(f"vlm/{s}_ids", ((d.enc_tokens if s == "enc" else d.ar_tokens),), "int32", (f"{s}_token",), pad=-1),
                  ArraySpec(f"vlm/{s}_mean", (d.layers, d.vlm_dim), "float32", ("layer", "vlm_dim"))]
        if d.span_means:
            specs.append(ArraySpec(f"vlm/{s}_mean_nospan", (d.layers, d.vlm_dim), "float32", ("layer", "vlm_dim")))
    if d.vision is not None:
        s_vis, k = d.vision
        specs += [ArraySpec("vlm/vision", (s_vis, d.vlm_dim), sd, ("vision_token", "vlm_dim"), **feat),
                  ArraySpec("vlm/deepstack", (k, s_vis, d.vlm_dim), sd, ("deepstack_level", "vision_token", "vlm_dim"), **feat)]
    specs += [
        ArraySpec("frames/past", (d.past_frames,), "int32", ("past_frame",)),
        ArraySpec("frames/future", (d.future_frames,), "int32", ("future_frame",)),
        ArraySpec("frames/vlm", (d.vlm_frames,), "int32", ("vlm_frame",)),
        ArraySpec("frames/boundary", (), "int32"),
        ArraySpec("meta/num_frames", (), "int32"),
        ArraySpec("meta/fps", (), "float32"),
        ArraySpec("done", (), "bool"),
        ArraySpec("failed", (), "bool"),
    ]
    specs += [ArraySpec(f"targets/{name}", tuple(t.shape), t.dtype, tuple(t.dims)) for name, t in d.targets.items()]
    return specs


# Per-sample strings live in Parquet tables beside the arrays (Zarr v3 has no core string type):
# tables/samples.parquet is written at creation, tables/shards/<shard>.parquet with each shard.
SAMPLE_COLUMNS = ("sample_id", "split", "source")
SHARD_COLUMNS = ("text", "failure")
STRING_ARRAYS_V1 = {"meta/sample_id": "sample_id", "meta/split": "split", "meta/source": "source",
                    "vlm/text": "text", "failure": "failure"}


def schema_to_json(specs: list[ArraySpec]) -> dict:
    return {sp.name: sp.to_json() for sp in specs}


def schema_from_json(d: dict) -> list[ArraySpec]:
    return [ArraySpec.from_json(name, v) for name, v in d.items()]
