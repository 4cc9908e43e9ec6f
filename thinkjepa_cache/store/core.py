"""The feature store: one Zarr v3 group per build, at a local path, any fsspec URL (s3://, gs://,
memory://) or `process://NAME` (held in this process, zarr's own MemoryStore). The only module that
knows Zarr; both stages use it, and readers get numpy or torch.

Per-sample arrays have the sample on axis 0 with one chunk per sample, grouped into shards of
`shard_samples` samples; a shard is always written whole by one writer (two writers of one shard lose
data). `done[i]` is written after sample i's shard: it is the commit marker for resume and verify.
Creation commits by one write of the root zarr.json with the full attributes (an atomic PUT on object
storage, like a file replace locally): until then the root says `thinkjepa_creating` and a rerun
recreates it. Layout and attributes: docs/store.md.
"""

from __future__ import annotations

import errno
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync

from ..infra.errors import CorruptData, RuntimeFailure, UserError, storage_problem
from . import tables
from .codec import decode, to_tensor
from .header import StoreHeader
from .schema import FORMAT, FORMAT_VERSION, SAMPLE_COLUMNS, SMALL_BYTES, STRING_ARRAYS_V1, ArraySpec
from .v1 import v1_header

CREATING = "thinkjepa_creating"
# process://NAME: a store held in this process's memory (zarr's MemoryStore over one dict per location),
# gone when the process ends. fsspec's memory:// is shared with other fsspec readers but runs every key
# through a worker thread; this is what the planner's in-memory encode uses (build/in_memory.py).
PROCESS = "process://"
_PROCESS_STORES: dict[str, dict] = {}
# Zarr skips chunks equal to the fill value; a committed shard must exist as an object (a missing one is
# how verify and the trainer find a lost shard), so every chunk is written, zeros included.
WRITE_EVERY_CHUNK = {"array.write_empty_chunks": True}


def chunk_codecs(compress: bool, clevel: int) -> list:
    """The bytes codecs of every chunk: zstd where it pays, then always a crc32c of the stored bytes (raw
    arrays too: a flipped bit in an uncompressed latent is otherwise a plausible number; its read cost
    is in docs/benchmarks.md)."""
    return ([BloscCodec(cname="zstd", clevel=clevel, shuffle="shuffle")] if compress else []) + [Crc32cCodec()]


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


def location(store) -> str:
    """A store location as a string: local paths as given, URLs unchanged (pathlib would mangle s3://)."""
    return str(store.location if isinstance(store, Store) else store)


def is_url(loc: str) -> bool:
    return "://" in loc and not loc.startswith("file://")


def absolute(loc: str) -> str:
    """A store location as a run records it: a local path made absolute (so the run opens it from any
    folder), a URL unchanged."""
    loc = str(loc)
    return loc if is_url(loc) or loc.startswith("file://") else str(Path(loc).absolute())


def kv_store(loc: str, read_only: bool):
    """The Zarr key-value store at a location: this process's memory for process://, fsspec for other URLs
    (credentials from that filesystem's usual environment and config files), the local filesystem otherwise."""
    if loc.startswith(PROCESS):  # reading a location never written finds an empty store (not a store)
        held = _PROCESS_STORES.get(loc, {}) if read_only else _PROCESS_STORES.setdefault(loc, {})
        return zarr.storage.MemoryStore(held, read_only=read_only)
    if is_url(loc):
        try:
            return zarr.storage.FsspecStore.from_url(loc, read_only=read_only)
        except (ImportError, ValueError) as e:  # e.g. s3:// without s3fs installed
            raise UserError(f"{loc}: cannot open this URL ({e}); install the fsspec filesystem for it (s3fs, gcsfs)") from None
    return zarr.storage.LocalStore(loc.removeprefix("file://"), read_only=read_only)


def bucket_exists(loc: str) -> bool:
    """Whether the bucket (the first component after the scheme) of a URL exists."""
    import fsspec

    fs, path = fsspec.core.url_to_fs(loc)
    try:
        return bool(fs.exists(path.split("/", 1)[0]))
    except Exception:  # cannot tell (e.g. no permission to list it): assume it does
        return True


async def _list(kv, prefix: str) -> list[str]:
    return [k async for k in kv.list_prefix(prefix)]


def keys(kv, prefix: str = "") -> list[str]:
    return sync(_list(kv, prefix))


def get_bytes(kv, key: str) -> bytes | None:
    buf = sync(kv.get(key, prototype=default_buffer_prototype()))
    return None if buf is None else buf.to_bytes()


def put_bytes(kv, key: str, data: bytes) -> None:
    sync(kv.set(key, default_buffer_prototype().buffer.from_bytes(data)))


def exists(loc) -> bool:
    """Whether anything is stored at the location (a store, a half-made one, or foreign files)."""
    loc = location(loc)
    if not is_url(loc):
        import os

        p = loc.removeprefix("file://")
        return os.path.isfile(p) or os.path.isdir(p) and bool(os.listdir(p))
    try:
        return bool(keys(kv_store(loc, read_only=True)))
    except FileNotFoundError:
        return False


def copy(src: str, dst: str) -> None:
    """Every key of the store at `src` written at `dst` (the in-memory encode's blank store, copied instead
    of created again: creating allocates every array's metadata one by one)."""
    a, b = kv_store(location(src), read_only=True), kv_store(location(dst), read_only=False)
    for key in keys(a):
        put_bytes(b, key, get_bytes(a, key))


def delete(loc: str) -> None:
    """Remove everything at a location (--overwrite, or a half-made store before it is recreated)."""
    loc = location(loc)
    if loc.startswith(PROCESS):
        _PROCESS_STORES.pop(loc, None)
    elif is_url(loc):
        kv = kv_store(loc, read_only=False)
        sync(kv.delete_dir(""))
    else:
        import shutil
        from pathlib import Path

        p = Path(loc.removeprefix("file://"))
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


class Store:
    """A store opened for writing (build, upgrade) or reading (train, verify, info)."""

    def __init__(self, loc: str, group: zarr.Group):
        self.location = loc
        self.root = group
        self.kv = group.store
        self._arrays: dict[str, zarr.Array] = {}
        self._header: StoreHeader | None = None

    def __repr__(self) -> str:
        return f"Store({self.location!r})"

    # ---- creation and opening -------------------------------------------------------------
    @classmethod
    def create(cls, loc, header: StoreHeader, clevel: int, samples: dict[str, list[str]] | None = None) -> "Store":
        """Allocate every array of the header's schema (no sample written yet), write the per-sample
        table, and commit the header (root attributes) last: a build killed while creating leaves a root
        marked `thinkjepa_creating`, which a rerun recreates."""
        loc = location(loc)
        num_samples, s = header.num_samples, header.shard_samples
        if not 1 <= s <= max(1, num_samples):
            raise ValueError(f"shard_samples {s} for {num_samples} samples")
        root = zarr.open_group(store=kv_store(loc, read_only=False), mode="w", zarr_format=3,
                               attributes={CREATING: True})
        for sp in header.schema():  # allocation only: rows are written through _array, which writes every chunk
            small = int(np.prod(sp.shape)) * np.dtype(sp.dtype).itemsize < SMALL_BYTES  # indices, lengths, labels
            chunks = (s if small else 1, *sp.shape)
            root.create_array(sp.name, shape=(num_samples, *sp.shape), dtype=sp.dtype, chunks=chunks,
                              shards=None if small else (s, *sp.shape), fill_value=sp.pad,
                              compressors=chunk_codecs(sp.compress or small, clevel),
                              dimension_names=sp.dimension_names,
                              attributes={"logical_dtype": sp.logical_dtype} if sp.logical_dtype else None)
        samples = samples or {c: [""] * num_samples for c in SAMPLE_COLUMNS}
        tables.write_node(root, num_samples, s, chunk_codecs(True, clevel))  # a leaf: Zarr readers pass the files quietly
        put_bytes(root.store, tables.SAMPLES, tables.encode_table({"sample": np.arange(num_samples), **samples}))
        full = header.to_attrs()
        root.attrs.put({**full, "attrs_sha256": fingerprint(full)})  # the commit of creation
        return cls(loc, root)

    @classmethod
    def open(cls, loc, mode: str = "r") -> "Store":
        """Open and check format and version; a foreign, half-made or newer store is a UserError saying
        what to do. Format v1 stores open for reading; writing needs v2 (`thinkjepa-cache upgrade`)."""
        loc = location(loc)
        try:
            kv = kv_store(loc, read_only=mode == "r")
            root = zarr.open_group(store=kv, mode=mode, zarr_format=3, use_consolidated=False)
            attrs = dict(root.attrs)
        except UserError:
            raise
        except (FileNotFoundError, zarr.errors.GroupNotFoundError, KeyError):
            if is_url(loc) and not loc.startswith(PROCESS) and not bucket_exists(loc):
                raise RuntimeFailure(f"{loc}: object storage: the bucket does not exist; create it or fix the URL") from None
            raise UserError(f"{loc}: not a thinkjepa store (no zarr.json); build one with `thinkjepa-cache build`") from None
        except Exception as e:  # unreachable storage, or a corrupt zarr.json
            line = storage_problem(e, loc)
            if line:
                raise RuntimeFailure(line) from None
            raise UserError(f"{loc}: cannot open store ({type(e).__name__}: {e})") from None
        if attrs.get(CREATING):
            raise UserError(f"{loc}: a build was killed while creating this store; rerun the build to recreate it")
        if attrs.get("format") != FORMAT:
            raise UserError(f"{loc}: not a thinkjepa store (format {attrs.get('format')!r})")
        version = attrs.get("format_version")
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise UserError(f"{loc}: store format version {version!r} is newer than this thinkjepa supports "
                            f"({FORMAT_VERSION}); upgrade thinkjepa")
        if version < 1:
            raise UserError(f"{loc}: store format version {version} is no longer supported; rebuild it")
        st = cls(loc, root)
        if mode != "r" and version < FORMAT_VERSION and not attrs.get("upgrading"):
            raise UserError(f"{loc}: store format v{version} can be read but not written; run "
                            f"`thinkjepa-cache upgrade {loc}` or rebuild with --overwrite")
        st.header  # parsed strictly here: a bad header stops every command at open
        return st

    @staticmethod
    def _root_attrs(loc) -> dict:
        """The root group's attributes as stored, {} where there is no readable Zarr group."""
        try:
            return dict(zarr.open_group(store=kv_store(location(loc), read_only=True), mode="r", zarr_format=3,
                                        use_consolidated=False).attrs)
        except Exception:
            return {}

    @staticmethod
    def is_creating(loc) -> bool:
        """A root left by a build killed while creating (safe to delete and recreate)."""
        return bool(Store._root_attrs(loc).get(CREATING))

    @staticmethod
    def is_ours(loc) -> bool:
        """Whether the location's root is a thinkjepa store, committed or half-made (its own header says
        so): the only thing --overwrite may delete."""
        attrs = Store._root_attrs(loc)
        return attrs.get("format") == FORMAT or bool(attrs.get(CREATING))

    # ---- attributes and schema ----------------------------------------------------------
    @property
    def attrs(self) -> dict:
        return dict(self.root.attrs)

    @property
    def header(self) -> StoreHeader:
        """The typed header (docs/store.md); v1 stores, which recorded no schema, get one from their arrays."""
        if self._header is None:
            if "schema" in self.root.attrs:
                self._header = StoreHeader.from_attrs(self.attrs, self.location)
            else:
                self._header = v1_header(self)
        return self._header

    def put_attrs(self, attrs: dict) -> None:
        """Replace the root attributes (with their hash): one write of the root zarr.json."""
        attrs = {k: v for k, v in attrs.items() if k != "attrs_sha256"}
        self.root.attrs.put({**attrs, "attrs_sha256": fingerprint(attrs)})
        self._header = None

    @property
    def version(self) -> int:
        return int(self.root.attrs["format_version"])

    @property
    def num_samples(self) -> int:
        return int(self.root.attrs["num_samples"])

    @property
    def shard_samples(self) -> int:
        return int(self.root.attrs["shard_samples"])

    def schema(self) -> dict[str, ArraySpec]:
        """The schema the store was built with (v2), or for a v1 store the arrays' own shapes and dtypes."""
        if "schema" in self.root.attrs:
            return {sp.name: sp for sp in self.header.schema()}
        return {name: ArraySpec(name, tuple(arr.shape[1:]), str(arr.dtype), tuple(f"axis{k}" for k in range(1, arr.ndim)),
                                arr.attrs.get("logical_dtype", "")) for name, arr in self._data_arrays().items()}

    def _walk(self) -> dict[str, zarr.Array]:
        import warnings

        out: dict[str, zarr.Array] = {}

        def walk(g: zarr.Group, prefix: str):
            with warnings.catch_warnings():  # a store made before `tables` was an array node: zarr warns per Parquet file
                warnings.simplefilter("ignore")
                members = sorted(g.members())
            for name, node in members:
                path = f"{prefix}{name}"
                if isinstance(node, zarr.Array):
                    out[path] = node
                else:
                    walk(node, path + "/")

        walk(self.root, "")
        return out

    def _data_arrays(self) -> dict[str, zarr.Array]:
        """The numeric per-sample arrays present: not v1's string arrays, not the tables node."""
        return {n: a for n, a in self._walk().items()
                if a.dtype.kind not in "OTU" and n not in STRING_ARRAYS_V1 and n != tables.NODE}

    def array_names(self) -> list[str]:
        """Every numeric array present, e.g. 'vjepa/past' (strings are table columns: `strings`)."""
        return list(self._data_arrays())

    def has(self, name: str) -> bool:
        try:
            self._array(name)
            return True
        except UserError:
            return False

    def _array(self, name: str) -> zarr.Array:
        if name not in self._arrays:
            try:
                with zarr.config.set(WRITE_EVERY_CHUNK):
                    self._arrays[name] = self.root[name]
            except KeyError:
                raise UserError(f"{self.location}: store has no array '{name}' (was it built for this task?)") from None
        return self._arrays[name]

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._array(name).shape)

    def on_disk(self, name: str) -> tuple[str, str, tuple[str, ...] | None, bool]:
        """(stored dtype, logical dtype, dimension names, compressed) of an array as its metadata says."""
        arr = self._array(name)
        dims = arr.metadata.dimension_names if arr.metadata.zarr_format == 3 else None
        return str(arr.dtype), arr.attrs.get("logical_dtype", ""), dims, bool(arr.compressors)

    def stored_bytes(self, name: str) -> int:
        return int(self._array(name).nbytes_stored())

    def integrity_problems(self, names: list[str]) -> list[str]:
        """Cheap checks before reading: the root attributes are as written (their sha256 is kept beside
        them), and every committed shard of `names` exists in the store (Zarr would read a missing one as
        its fill value). Through the store API, so it works on object storage."""
        return self.attrs_problems() + [self.missing_text(*m) for m in self.missing_shards(names)]

    def attrs_problems(self) -> list[str]:
        attrs = self.attrs
        recorded = attrs.pop("attrs_sha256", None)
        if recorded is not None and fingerprint(attrs) != recorded:
            return ["root attributes were edited after the build (attrs_sha256 does not match)"]
        return []

    def missing_shards(self, names: list[str]) -> list[tuple[str, int, str]]:
        """(array, shard, key) of every committed shard of `names` whose stored object is missing."""
        done = self.done_mask()
        shards = sorted({int(i) // self.shard_samples for i in np.flatnonzero(done)})
        out = []
        for name in names:
            stored = set(keys(self.kv, f"{name}/c/"))
            out += [(name, sh, key) for sh in shards for key in self._object_keys(name, sh) if key not in stored]
        return out

    def _object_keys(self, name: str, shard: int) -> list[str]:
        """The keys of the stored objects (shards, or chunks of unsharded arrays) holding one shard's rows."""
        arr = self._array(name)
        per_object = (arr.shards or arr.chunks)[0]  # samples per stored object along axis 0
        lo, hi = self.shard_range(shard)
        return [f"{name}/c/" + "/".join([str(obj)] + ["0"] * (arr.ndim - 1))
                for obj in sorted({i // per_object for i in range(lo, hi)})]

    def drop_shard_object(self, name: str, shard: int) -> None:
        """Delete the stored object(s) of one shard of a sharded array before the shard is written whole:
        zarr's sharded writer reads an existing shard's index first, so a damaged or truncated one would
        make every rebuild of it fail ("checksum do not match")."""
        if self._array(name).shards:
            for key in self._object_keys(name, shard):
                sync(self.kv.delete(key))

    def missing_text(self, name: str, shard: int, key: str) -> str:
        lo, hi = self.shard_range(shard)
        return f"{name}: shard {shard} (samples {lo}-{hi - 1}) is missing from the store ({key})"

    # ---- writing ------------------------------------------------------------------------
    def shard_range(self, shard: int) -> tuple[int, int]:
        s = self.shard_samples
        return shard * s, min((shard + 1) * s, self.num_samples)

    @property
    def num_shards(self) -> int:
        return -(-self.num_samples // self.shard_samples)

    def write(self, name: str, lo: int, values: np.ndarray) -> None:
        """Rows lo:lo+len(values) of one array (whole shards only: one writer per shard)."""
        self._array(name)[lo:lo + len(values)] = values

    def write_shard(self, shard: int, data: dict[str, np.ndarray], done: np.ndarray, failed: np.ndarray,
                    reasons: list[str], texts: list[str] | None = None) -> None:
        """Write one whole shard (every array's rows lo:hi and its table of strings), then its failed and
        done markers: the commit."""
        lo, hi = self.shard_range(shard)
        try:
            for name, values in data.items():
                if values.shape[0] != hi - lo:
                    raise ValueError(f"{name}: shard {shard} needs {hi - lo} rows, got {values.shape[0]}")
                self.drop_shard_object(name, shard)  # a damaged old shard index is never read back
                self.write(name, lo, values)
            texts = texts if texts is not None else [""] * (hi - lo)
            put_bytes(self.kv, tables.shard_key(shard),
                      tables.encode_table({"sample": np.arange(lo, hi), "text": texts, "failure": list(reasons)}))
            self.write("failed", lo, failed)
            self.write("done", lo, done)  # last: the commit marker
        except OSError as e:
            if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            raise RuntimeFailure(f"disk full writing shard {shard} (samples {lo}-{hi - 1}) of {self.location}: free space "
                                 "and rerun; the shards committed before it are kept and the build resumes at this one") from e

    # ---- reading --------------------------------------------------------------------------
    def done_mask(self) -> np.ndarray:
        return np.asarray(self._rows("done", slice(None)), dtype=bool)

    def shard_markers(self, shard: int) -> tuple[np.ndarray, np.ndarray]:
        """(done, failed) of one shard's samples, read from that shard's rows only."""
        rows = slice(*self.shard_range(shard))
        return (np.asarray(self._rows("done", rows), dtype=bool), np.asarray(self._rows("failed", rows), dtype=bool))

    def strings(self, column: str, shards: list[int] | None = None) -> np.ndarray:
        """A per-sample string column (sample_id, split, source: all samples; text, failure: the given
        shards' samples, '' elsewhere), from the Parquet tables (v2) or the string arrays (v1)."""
        if self.version < 2 and not self._has_tables():
            name = {v: k for k, v in STRING_ARRAYS_V1.items()}[column]
            return np.array(self._array(name)[:].tolist(), dtype=str)
        if column in SAMPLE_COLUMNS or column in self.sample_columns():
            return self.table(tables.SAMPLES)[column].astype(str)
        out = np.full(self.num_samples, "", dtype=object)
        for sh in range(self.num_shards) if shards is None else shards:
            raw = get_bytes(self.kv, tables.shard_key(sh))
            if raw is not None:
                t = tables.decode_table(raw, f"{self.location}: {tables.shard_key(sh)}")
                out[t["sample"]] = t[column]
        return out.astype(str)

    def sample_columns(self) -> list[str]:
        """The per-sample columns of the samples table: sample_id, split, source and, for stores built
        since they were recorded, the manifest's group and label (what `eval --by` groups on)."""
        if self.version < 2 and not self._has_tables():
            return list(SAMPLE_COLUMNS)
        return [c for c in self.table(tables.SAMPLES) if c != "sample"]

    def put_table(self, key: str, columns: dict) -> None:
        put_bytes(self.kv, key, tables.encode_table(columns))

    def table(self, key: str) -> dict[str, np.ndarray]:
        """One Parquet table of the store, its page checksums verified; missing or damaged: CorruptData."""
        raw = get_bytes(self.kv, key)
        if raw is None:
            raise CorruptData(f"{self.location}: {key} is missing from the store; run `thinkjepa-cache verify {self.location}`",
                              "missing")
        return tables.decode_table(raw, f"{self.location}: {key}")

    def _has_tables(self) -> bool:
        return bool(sync(self.kv.exists(tables.SAMPLES)))

    def failures(self) -> dict[int, str]:
        failed = np.asarray(self._rows("failed", slice(None)), dtype=bool)
        idx = np.flatnonzero(failed)
        if not len(idx):
            return {}
        reasons = self.strings("failure", sorted({int(i) // self.shard_samples for i in idx}))
        return {int(i): str(reasons[i]) for i in idx}

    def _rows(self, name: str, index) -> np.ndarray:
        """Stored values of rows of one array. A chunk that fails its checksum or does not decode is a
        RuntimeFailure naming the array, the shard and its samples; unreachable storage says so."""
        arr = self._array(name)
        try:
            return arr[index]
        except Exception as e:
            line = storage_problem(e, self.location)
            if line:
                raise RuntimeFailure(line) from e
            why = "crc32c checksum does not match" if "checksum" in str(e).lower() else \
                f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            raise CorruptData(f"{self.location}: {self.damage(name, index)} cannot be read ({why}); run `thinkjepa-cache "
                              f"verify {self.location}` to list every damaged sample, then `verify --uncommit` and rerun "
                              "the build to rebuild their shards", why) from e

    def damage(self, name: str, index) -> str:
        """'<array> shard k (samples a-b)' for the rows `index` (an int or a slice) of an array."""
        lo = index if isinstance(index, (int, np.integer)) else (index.start or 0)
        hi = lo + 1 if isinstance(index, (int, np.integer)) else min(index.stop or self.num_samples, self.num_samples)
        shards = sorted({i // self.shard_samples for i in range(int(lo), max(int(lo) + 1, int(hi)))})
        a, b = self.shard_range(shards[0])[0], self.shard_range(shards[-1])[1] - 1
        return f"{name} shard{'s' if len(shards) > 1 else ''} {','.join(map(str, shards))} (samples {a}-{b})"

    def read(self, name: str, index) -> np.ndarray:
        """Rows of an array as numbers (bf16 bits decoded to float32: exact)."""
        return decode(self._rows(name, index), self._array(name).attrs.get("logical_dtype", ""))

    def read_tensor(self, name: str, lo: int, hi: int):
        """Rows lo:hi as a torch tensor in the logical dtype: bf16 bits become torch.bfloat16 without a
        float32 round trip (half the bytes through the loader and to the GPU)."""
        return to_tensor(self._rows(name, slice(lo, hi)), self._array(name).attrs.get("logical_dtype", ""))

    def zarr_array(self, name: str) -> zarr.Array:
        """The raw Zarr array, for the store package's own views (Dask, xarray) and its upgrade."""
        return self._array(name)
