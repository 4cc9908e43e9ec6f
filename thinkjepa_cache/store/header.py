"""The store header: a store's root attributes as one typed object. The build and the synthetic store
write it; the trainer, `info`, `verify`, the views and `upgrade` read it. An unknown or missing key is
a UserError that says what to do, never a default. Shapes come from `dims` (the schema's inputs);
`schema` is derived from it and written beside it for readers that do not know StoreDims.

Headers written before `dims` existed (store v2 from thinkjepa <= 0.4) carry the schema only: `dims`
is recovered from it exactly (`dims_from_schema`), and `upgrade` writes it. v1 stores record neither;
their dims come from the arrays' shapes (store/v1.py), the one place shapes are read that way.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
from dataclasses import dataclass, field

from ..formats.pipeline import pipeline_from_dict
from ..infra.errors import UserError
from ..infra.version import __version__
from .schema import FORMAT, FORMAT_VERSION, ArraySpec, StoreDims, TargetSpec, schema_from_json, schema_to_json, store_schema

# documentation written into every header (read by people, not code)
NOTES = {"layer_semantics": "vlm layer l = the raw output of decoder layer l (a forward hook), before any final norm",
         "means": "vlm/<stream>_mean: float32 mean over the sample's valid tokens of the unrounded states; "
                  "_nospan: the same with the thinking span (<think> .. </think>, markers included) left out"}
TRANSIENT = {"thinkjepa_creating", "upgrading", "attrs_sha256"}  # state and integrity keys, not header fields


@dataclass(frozen=True)
class StoreHeader:
    """Everything a store says about itself: what it holds (dims, layers, samples and shards), how it was
    made (dataset, task, prompt, models, build config) and its provenance (format, version, creation)."""

    dataset: str
    task: str
    dims: StoreDims
    num_samples: int
    shard_samples: int
    layers: tuple[int, ...]  # the stored VLM decoder layer numbers, in the layer axis's order
    prompt: str
    models: dict  # identity of the frozen models (hub ids or folders, revisions, compute dtype)
    special_ids: dict  # token ids the trainer needs: {"think": [<think>, </think>]} where the VLM has them
    build: dict  # the build config a resumed build must match (pipeline, models, manifest fingerprint)
    format_version: int = FORMAT_VERSION
    thinkjepa_version: str = __version__
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    upgraded_from: int | None = None

    def __post_init__(self):
        if len(self.layers) != self.dims.layers:
            raise ValueError(f"{len(self.layers)} layer numbers for {self.dims.layers} stored layers")

    @property
    def pipeline(self):
        """The pipeline the build recorded, typed and checked like a pipeline file (None for a store no
        pipeline built, e.g. the synthetic one)."""
        raw = self.build.get("pipeline")
        if raw is None:
            return None
        return pipeline_from_dict(raw, "the store's recorded pipeline")

    @property
    def sampling(self):
        """The recorded sampling protocol (observation ratio, dense and VLM frames, stride), or None."""
        p = self.pipeline
        return None if p is None else p.sampling

    @property
    def frames_per_step(self) -> int:
        """Dense frames per V-JEPA latent step (the tubelet, over any frame repetition)."""
        return self.dims.past_frames // self.dims.past_steps

    def schema(self) -> list[ArraySpec]:
        return store_schema(self.dims)

    def to_attrs(self) -> dict:
        """The root attributes, JSON types only (models and build may carry other values: as strings)."""
        d = dataclasses.asdict(self)
        d["layers"] = list(self.layers)
        d["dims"] = dims_to_json(self.dims)
        if d["upgraded_from"] is None:
            del d["upgraded_from"]
        attrs = {"format": FORMAT, **d, "dtype": self.dims.logical_dtype, "schema": schema_to_json(self.schema()), **NOTES}
        return json.loads(json.dumps(attrs, default=str))

    @classmethod
    def from_attrs(cls, attrs: dict, where: str) -> "StoreHeader":
        """Parse root attributes strictly: unknown keys (a newer thinkjepa wrote them) and missing ones
        (a damaged or foreign header) are errors naming the key."""
        attrs = {k: v for k, v in attrs.items() if k not in TRANSIENT}
        names = {f.name for f in dataclasses.fields(cls)}
        known = names | {"format", "dtype", "schema", *NOTES}
        unknown = sorted(set(attrs) - known)
        if unknown:
            raise UserError(f"{where}: the store header has unknown key {unknown[0]!r}: written by a newer thinkjepa? "
                            "upgrade thinkjepa")
        if "dims" not in attrs and "schema" in attrs:  # a v2 header from before dims: recovered exactly
            attrs = {**attrs, "dims": dims_to_json(dims_from_schema(attrs["schema"]))}
        missing = sorted(names - {"upgraded_from"} - set(attrs))  # only an upgrade's record is optional
        if missing:
            raise UserError(f"{where}: the store header lacks {missing[0]!r} (a damaged or foreign store); "
                            "rebuild it, or run `thinkjepa-cache verify` on it")
        try:
            values = {k: attrs[k] for k in names if k in attrs}
            values["dims"] = dims_from_json(attrs["dims"])
            values["layers"] = tuple(int(x) for x in attrs["layers"])
            header = cls(**values)
        except (TypeError, ValueError, KeyError) as e:
            raise UserError(f"{where}: the store header is malformed ({type(e).__name__}: {e})") from None
        if "schema" in attrs and schema_to_json(header.schema()) != attrs["schema"]:
            raise UserError(f"{where}: the store header's schema does not follow from its dims (edited by hand?); "
                            "run `thinkjepa-cache verify` and rebuild")
        return header


def dims_to_json(d: StoreDims) -> dict:
    out = dataclasses.asdict(d)
    out["vision"] = None if d.vision is None else list(d.vision)
    out["targets"] = {k: {"shape": list(t.shape), "dtype": t.dtype, "dims": list(t.dims)} for k, t in d.targets.items()}
    return out


def dims_from_json(d: dict) -> StoreDims:
    """StoreDims from its JSON; an unknown or missing field is a KeyError naming it."""
    names = {f.name for f in dataclasses.fields(StoreDims)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise KeyError(f"dims.{unknown[0]} is not a StoreDims field")
    targets = {k: TargetSpec(tuple(t["shape"]), t["dtype"], tuple(t["dims"])) for k, t in d.get("targets", {}).items()}
    vision = d.get("vision")
    return StoreDims(**{**d, "targets": targets, "vision": None if vision is None else tuple(vision)})


def dims_from_schema(schema_json: dict) -> StoreDims:
    """The StoreDims whose schema this is (every field shows in some array's shape, dtype or presence)."""
    s = {sp.name: sp for sp in schema_from_json(schema_json)}
    past, fut = s["vjepa/past"], s["vjepa/future"]
    mean = s["vlm/enc_mean"]
    vision = (s["vlm/vision"].shape[0], s["vlm/deepstack"].shape[0]) if "vlm/vision" in s else None
    targets = {n.split("/", 1)[1]: TargetSpec(sp.shape, sp.dtype, sp.dims) for n, sp in s.items() if n.startswith("targets/")}
    return StoreDims(past.shape[0], fut.shape[0], past.shape[1], past.shape[2], mean.shape[0], mean.shape[1],
                     s["vlm/enc_ids"].shape[0], s["vlm/ar_ids"].shape[0], s["frames/past"].shape[0],
                     s["frames/future"].shape[0], s["frames/vlm"].shape[0], logical_dtype=past.logical_dtype,
                     keep_tokens="vlm/enc" in s, span_means="vlm/enc_mean_nospan" in s, vision=vision, targets=targets,
                     compress_features=past.compress)
