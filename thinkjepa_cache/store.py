"""The feature store: one Zarr v3 group per build. The only module that knows Zarr; both stages use it.

Per-sample arrays have the sample on axis 0 with one chunk per sample, grouped into shards of
`shard_samples` samples; a shard is always written whole by one writer (two writers of one shard lose
data). `done[i]` is written after sample i's shard: it is the commit marker for resume and verify.
bfloat16 is stored as uint16 bits with `logical_dtype` in the array's attributes; readers return floats.
Layout and attributes: docs/store.md.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from . import __version__
from .errors import UserError

FORMAT = "thinkjepa-store"
FORMAT_VERSION = 1
SMALL_BYTES = 4096  # per-sample arrays smaller than this get one chunk per shard instead of one per sample


@dataclass(frozen=True)
class ArraySpec:
    """One per-sample array: its per-sample shape, stored dtype and logical dtype."""

    name: str
    shape: tuple[int, ...]
    dtype: str  # numpy dtype on disk ("uint16" for bf16 bits, "str" for text)
    logical_dtype: str = ""
    compress: bool = True


def storage_dtype(logical: str) -> str:
    return {"bfloat16": "uint16", "float16": "float16", "float32": "float32"}[logical]


def fingerprint(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: d}


def config_difference(old: dict, new: dict) -> list[str]:
    """Human-readable keys that differ between two build configs."""
    a, b = _flatten(old), _flatten(new)
    return [f"{k}: store has {a.get(k)!r}, this build has {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


class Store:
    """A store opened for writing (build) or reading (train, verify, info)."""

    def __init__(self, path: Path, group: zarr.Group):
        self.path = Path(path)
        self.root = group

    # ---- creation and opening -------------------------------------------------------------
    @classmethod
    def create(cls, path: Path, specs: list[ArraySpec], num_samples: int, shard_samples: int, clevel: int,
               attrs: dict, init=None) -> "Store":
        """Allocate every array (no sample written yet); attributes carry the build config and provenance.

        The store is made in `<path>.partial`, `init(store)` fills what belongs to its creation (the
        manifest's ids), and only then is it renamed to `path`: a build killed while creating leaves
        no half-made store behind.
        """
        import shutil

        path = Path(path)
        tmp = path.with_name(path.name + ".partial")
        if tmp.exists():
            shutil.rmtree(tmp)
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        codec = BloscCodec(cname="zstd", clevel=clevel, shuffle="shuffle")
        s = min(shard_samples, num_samples)
        for sp in specs:
            kw = dict(shape=(num_samples, *sp.shape), chunks=(1, *sp.shape), shards=(s, *sp.shape),
                      compressors=[codec] if sp.compress else None, fill_value=0)
            if sp.dtype == "str":
                kw = dict(shape=(num_samples,), chunks=(s,), fill_value="")
            elif int(np.prod(sp.shape)) * np.dtype(sp.dtype).itemsize < SMALL_BYTES:  # indices, lengths, labels
                kw = dict(shape=(num_samples, *sp.shape), chunks=(s, *sp.shape), compressors=[codec], fill_value=0)
            arr = root.create_array(sp.name, dtype=sp.dtype if sp.dtype != "str" else str, **kw)
            if sp.logical_dtype:
                arr.attrs["logical_dtype"] = sp.logical_dtype
        full = json.loads(json.dumps({
            "format": FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "num_samples": num_samples, "shard_samples": s, **attrs,
        }, default=str))
        root.attrs.update({**full, "attrs_sha256": fingerprint(full)})
        if init is not None:
            init(cls(tmp, root))
        tmp.rename(path)
        return cls(path, zarr.open_group(str(path), mode="r+", zarr_format=3))

    @classmethod
    def open(cls, path: Path, mode: str = "r") -> "Store":
        """Open and check format and version; a foreign or newer store is a UserError saying what to do."""
        path = Path(path)
        if not (path / "zarr.json").is_file():
            raise UserError(f"{path}: not a thinkjepa store (no zarr.json); build one with `thinkjepa-cache build`")
        try:
            root = zarr.open_group(str(path), mode=mode, zarr_format=3)
            attrs = dict(root.attrs)
        except Exception as e:  # a corrupt zarr.json
            raise UserError(f"{path}: cannot open store ({type(e).__name__}: {e})") from None
        if attrs.get("format") != FORMAT:
            raise UserError(f"{path}: not a thinkjepa store (format {attrs.get('format')!r})")
        version = attrs.get("format_version")
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise UserError(f"{path}: store format version {version!r} is newer than this thinkjepa supports "
                            f"({FORMAT_VERSION}); upgrade thinkjepa")
        if version < FORMAT_VERSION:
            raise UserError(f"{path}: store format version {version} is older than {FORMAT_VERSION}; rebuild it")
        return cls(path, root)

    @property
    def attrs(self) -> dict:
        return dict(self.root.attrs)

    @property
    def num_samples(self) -> int:
        return int(self.root.attrs["num_samples"])

    @property
    def shard_samples(self) -> int:
        return int(self.root.attrs["shard_samples"])

    def has(self, name: str) -> bool:
        try:
            self.root[name]
            return True
        except KeyError:
            return False

    def array(self, name: str) -> zarr.Array:
        try:
            return self.root[name]
        except KeyError:
            raise UserError(f"{self.path}: store has no array '{name}' (was it built for this task?)") from None

    def arrays(self) -> dict[str, zarr.Array]:
        """Every array by its path, e.g. 'vjepa/past'."""
        out: dict[str, zarr.Array] = {}

        def walk(g: zarr.Group, prefix: str):
            for name, node in sorted(g.members()):
                path = f"{prefix}{name}"
                if isinstance(node, zarr.Array):
                    out[path] = node
                else:
                    walk(node, path + "/")

        walk(self.root, "")
        return out

    def integrity_problems(self, names: list[str]) -> list[str]:
        """Cheap checks before reading: the root attributes are as written (their sha256 is kept beside
        them), and every committed shard of `names` exists on disk (zarr would read a missing one as zeros)."""
        problems = []
        attrs = self.attrs
        recorded = attrs.pop("attrs_sha256", None)
        if recorded is not None and fingerprint(attrs) != recorded:
            problems.append("root attributes were edited after the build (attrs_sha256 does not match)")
        done = self.done_mask()
        shards = sorted({int(i) // self.shard_samples for i in np.flatnonzero(done)})
        for name in names:
            arr = self.array(name)
            for sh in shards:
                key = "c/" + "/".join([str(sh)] + ["0"] * (arr.ndim - 1))
                if not (self.path / name / key).is_file():
                    problems.append(f"{name}: shard {sh} (samples {sh * self.shard_samples}-) is missing on disk ({key})")
        return problems

    # ---- writing ------------------------------------------------------------------------
    def shard_range(self, shard: int) -> tuple[int, int]:
        s = self.shard_samples
        return shard * s, min((shard + 1) * s, self.num_samples)

    @property
    def num_shards(self) -> int:
        return -(-self.num_samples // self.shard_samples)

    def write_shard(self, shard: int, data: dict[str, np.ndarray], done: np.ndarray, failed: np.ndarray,
                    reasons: list[str]) -> None:
        """Write one whole shard (every array's rows lo:hi), then its done/failed markers: the commit."""
        lo, hi = self.shard_range(shard)
        for name, values in data.items():
            arr = self.array(name)
            if values.shape[0] != hi - lo:
                raise ValueError(f"{name}: shard {shard} needs {hi - lo} rows, got {values.shape[0]}")
            arr[lo:hi] = values
        self.array("failure")[lo:hi] = np.asarray(reasons, dtype=object)
        self.array("failed")[lo:hi] = failed
        self.array("done")[lo:hi] = done  # last: the commit marker

    def finalize(self) -> None:
        import warnings

        with warnings.catch_warnings():  # zarr notes that consolidated metadata is not yet in the v3 spec
            warnings.simplefilter("ignore")
            zarr.consolidate_metadata(str(self.path))

    # ---- reading --------------------------------------------------------------------------
    def done_mask(self) -> np.ndarray:
        return np.asarray(self.array("done")[:], dtype=bool)

    def failures(self) -> dict[int, str]:
        failed = np.asarray(self.array("failed")[:], dtype=bool)
        reasons = self.array("failure")[:]
        return {int(i): str(reasons[i]) for i in np.flatnonzero(failed)}

    def read(self, name: str, index) -> np.ndarray:
        """Rows of an array as real numbers (bf16 bits decoded to float32)."""
        arr = self.array(name)
        return decode(arr[index], arr.attrs.get("logical_dtype", ""))


def encode(values, logical: str) -> np.ndarray:
    """torch/numpy floats -> the on-disk representation of `logical` (bf16 -> uint16 bits)."""
    import torch

    t = values if isinstance(values, torch.Tensor) else torch.as_tensor(values)
    if logical == "bfloat16":
        return t.detach().to("cpu", torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    return t.detach().to("cpu", getattr(torch, logical)).numpy()


def decode(values: np.ndarray, logical: str) -> np.ndarray:
    """On-disk values -> float32 for bf16 (exact: bf16 is the top half of float32), unchanged otherwise."""
    if logical == "bfloat16":
        return (np.asarray(values, dtype=np.uint16).astype(np.uint32) << 16).view(np.float32)
    return np.asarray(values)


def dask_array(store: Store | Path, name: str):
    """A lazy float Dask array over one store array (one Dask chunk per shard; bf16 decoded)."""
    import dask.array as da

    st = store if isinstance(store, Store) else Store.open(Path(store))
    arr = st.array(name)
    d = da.from_zarr(arr, chunks=(st.shard_samples, *arr.shape[1:]))
    logical = arr.attrs.get("logical_dtype", "")
    if logical == "bfloat16":
        return d.map_blocks(decode, logical, dtype=np.float32)
    return d
