"""Read-only views of a store: info (sizes, provenance), verify (the store matches its schema and its
committed samples are sane), inspect (the lines that open it with Dask and xarray)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from ..infra.errors import CorruptData
from ..infra.lease import store_lease
from ..store import Store, dask_array, tables
from ..store.schema import STRING_ARRAYS_V1


def store_info(loc) -> str:
    st = Store.open(loc)
    done, failures = st.done_mask(), st.failures()
    h = st.header
    d = h.dims
    lines = [f"{st.location}: thinkjepa-store v{h.format_version}, dataset {h.dataset}, task {h.task}",
             f"samples: {h.num_samples} total, {int(done.sum())} done, {len(failures)} failed, "
             f"{h.num_samples - int(done.sum()) - len(failures)} pending; shard {h.shard_samples} samples",
             f"window: {d.past_steps} past + {d.future_steps} future latent steps ({d.past_frames} + {d.future_frames} "
             f"frames), {d.patches} patches x {d.dim}; VLM: {d.vlm_frames} frames, {d.enc_tokens} prefill + "
             f"{d.ar_tokens} thinking tokens x {d.vlm_dim}",
             *([f"sampling: {json.dumps(dataclasses.asdict(h.sampling))}"] if h.sampling is not None else []),
             f"models: {json.dumps(h.models)}",
             f"layers: {list(h.layers)}  prompt: {h.prompt!r}  dtype: {d.logical_dtype}"
             f"  tokens: {'kept' if st.has('vlm/enc') else 'not stored (means only)'}",
             f"created {h.created} by thinkjepa {h.thinkjepa_version}"
             + (f" (upgraded from v{h.upgraded_from})" if h.upgraded_from else ""), "arrays:"]
    if st.version < 2:
        lines.insert(1, f"format v1: readable; `thinkjepa-cache upgrade {st.location}` adds the cached guidance means")
    rows = []
    for name in st.array_names():
        shape = st.shape(name)
        stored, logical, dims, _ = st.on_disk(name)
        disk = st.stored_bytes(name)
        raw = int(np.prod(shape)) * np.dtype(stored).itemsize
        dtype = stored + (f" ({logical})" if logical else "")
        rows.append((name, str(shape), dtype, ",".join(dims or ()), f"{disk / 1e6:.3f} MB",
                     f"{raw / disk:.2f}x" if disk else "-"))
    widths = [max(len(r[k]) for r in rows) for k in range(6)]  # columns as wide as their longest entry
    for r in rows:
        lines.append("  " + "  ".join(c.ljust(w) if k < 4 else c.rjust(w) for k, (c, w) in enumerate(zip(r, widths))))
    if st.version >= 2:
        lines.append("tables: tables/samples.parquet (sample_id, split, source), tables/shards/*.parquet (text, failure)")
    for i, r in sorted(failures.items())[:20]:
        lines.append(f"failed [{i}] {r}")
    return "\n".join(lines)


def schema_problems(st: Store) -> list[str]:
    """Every array of the schema is present with the schema's shape on every axis, its dtype and (v2) its
    dimension names; no array outside the schema."""
    problems = []
    schema = st.schema()
    present = set(st.array_names())
    n = st.num_samples
    for name, sp in schema.items():
        if name not in present:
            problems.append(f"{name}: in the schema but missing from the store")
            continue
        want, got = (n, *sp.shape), st.shape(name)
        if got != want:
            axis = next((k for k in range(max(len(want), len(got))) if k >= len(want) or k >= len(got) or want[k] != got[k]))
            problems.append(f"{name}: shape {got} != schema {want} (axis {axis})")
        stored, logical, dims, _ = st.on_disk(name)
        if stored != sp.dtype or logical != sp.logical_dtype:
            problems.append(f"{name}: dtype {stored}/{logical or '-'} != schema {sp.dtype}/{sp.logical_dtype or '-'}")
        if st.version >= 2 and tuple(dims or ()) != sp.dimension_names:
            problems.append(f"{name}: dimension names {dims} != schema {sp.dimension_names}")
    if st.version >= 2:
        problems += [f"{name}: not in the store's schema" for name in sorted(present - set(schema))
                     if name not in STRING_ARRAYS_V1]
    return problems


def verify_store(loc) -> tuple[list[str], int]:
    """(problems, samples checked)."""
    problems, checked, _ = verify_report(loc)
    return problems, checked


def verify_report(loc) -> tuple[list[str], int, set[int]]:
    """(problems, samples checked, damaged committed samples). Checks the schema, then reads every
    committed sample of every array (each chunk's crc32c is checked on read)."""
    st = Store.open(loc)
    problems = schema_problems(st)
    damaged: set[int] = set()
    if problems:  # reading arrays of the wrong shape would only repeat the same finding per sample
        return problems, 0, damaged
    done = st.done_mask()
    idx = np.flatnonzero(done)
    names = [n for n in st.array_names() if n not in ("done", "failed", tables.NODE)]
    lost = st.missing_shards(names + ["done"])  # any array: a missing chunk would read as its fill value
    problems += st.attrs_problems() + [st.missing_text(*m) for m in lost]
    for _, sh, _ in lost:  # a lost shard object: every committed sample of it is damaged
        lo, hi = st.shard_range(sh)
        damaged.update(int(i) for i in idx if lo <= i < hi)
    problems += table_problems(st, idx, damaged)
    enc_len, ar_len = st.read("vlm/enc_len", slice(None)), st.read("vlm/ar_len", slice(None))
    s_enc, s_ar = st.shape("vlm/enc_ids")[1], st.shape("vlm/ar_ids")[1]
    for i in idx:
        for name in names:
            try:
                x = st.read(name, int(i))
            except CorruptData as e:  # a chunk that fails its checksum or does not decode
                problems.append(f"sample {i} {name}: unreadable ({e.reason})")
                damaged.add(int(i))
                continue
            if x.dtype.kind == "f" and not np.isfinite(x).all():
                problems.append(f"sample {i} {name}: non-finite values")
                damaged.add(int(i))
        if not 0 < enc_len[i] <= s_enc or not 0 < ar_len[i] <= s_ar:
            problems.append(f"sample {i}: token lengths out of range (enc {enc_len[i]}, ar {ar_len[i]})")
        b = st.read("frames/boundary", int(i))
        if st.read("frames/past", int(i)).max() >= b or st.read("frames/vlm", int(i)).max() >= b:
            problems.append(f"sample {i}: past or VLM frame indices reach the boundary {b} (leakage)")
    return problems, len(idx), damaged


def table_problems(st: Store, idx: np.ndarray, damaged: set[int]) -> list[str]:
    """The Parquet tables readers trust (splits, ids, sources; per shard the text and failure reasons):
    each present and passing its page checksums. A damaged shard table damages its committed samples
    (uncommit + rebuild rewrites it); a damaged samples table is rewritten from the manifest by a build."""
    if st.version < 2 and not st.has(tables.NODE):
        return []
    problems = []
    try:
        st.table(tables.SAMPLES)
    except CorruptData as e:
        problems.append(f"{tables.SAMPLES}: {e.reason} (rerun the build: it rewrites this table from the manifest)")
    for sh in sorted({int(i) // st.shard_samples for i in idx}):
        try:
            st.table(tables.shard_key(sh))
        except CorruptData as e:
            lo, hi = st.shard_range(sh)
            problems.append(f"{tables.shard_key(sh)}: {e.reason} (samples {lo}-{hi - 1})")
            damaged.update(int(i) for i in idx if lo <= i < hi)
    return problems


def inspect_text(loc) -> str:
    st = Store.open(loc)
    q = repr(st.location)
    lines = [f"# {st.location}: open any array lazily as floats (bf16 decoded) with the helpers:",
             "from thinkjepa_cache.store import dask_array, open_xarray",
             f"past = dask_array({q}, 'vjepa/past')   # then e.g. past[:8].mean().compute()",
             f"vlm = open_xarray({q}, 'vlm')          # an xarray Dataset with labelled dimensions", "",
             "# or with xarray directly (bf16 arrays come back as uint16 bits):",
             "import xarray as xr",
             f"ds = xr.open_zarr({q}, group='vjepa', zarr_format=3, consolidated=False)",
             "# per-sample strings: tables/samples.parquet and tables/shards/*.parquet (pandas.read_parquet)", "",
             "# arrays:"]
    for name in st.array_names():
        d = dask_array(st, name)
        dims = st.on_disk(name)[2]
        lines.append(f"{name:22s} {d.shape} {d.dtype} chunks={d.chunksize} dims={tuple(dims) if dims else '-'}")
    return "\n".join(lines)


def uncommit(loc, samples: set[int]) -> list[int]:
    """Clear the commit markers of the whole shards holding `samples` (damaged ones, from verify), under
    the store's lease, so the next build rebuilds exactly those shards; returns the shards."""
    with store_lease(str(Store.open(loc).location)):
        st = Store.open(loc, mode="r+")
        shards = sorted({int(i) // st.shard_samples for i in samples})
        for sh in shards:
            lo, hi = st.shard_range(sh)
            st.write("done", lo, np.zeros(hi - lo, dtype=bool))  # first: the shard is no longer committed
            st.write("failed", lo, np.zeros(hi - lo, dtype=bool))
    return shards
