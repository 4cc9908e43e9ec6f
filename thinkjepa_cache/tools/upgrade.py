"""`thinkjepa-cache upgrade`: a format v1 store becomes v2 in place, resumably; a v2 store made before the
`tables` node was an array gets that node (so zarr-python walks it without warnings).

Steps, each safe to redo: (1) the guidance means are computed shard by shard from the stored bf16
tokens (progress kept in the root attribute `upgrading`, so a killed upgrade continues at the next
shard); (2) per-sample strings are copied into the Parquet tables; (3) every array's zarr.json gets its
dimension names; (4) the root attributes are rewritten once as v2 with the schema (the commit); (5) the
v1 string arrays are removed. v1 means come from bf16-rounded tokens, a v2 build's from the unrounded
states: they agree within bf16 rounding (tests/cache/test_store.py).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import zarr
from zarr.core.sync import sync

from ..datasets import get_adapter
from ..formats.pipeline import pipeline_from_dict
from ..infra.errors import UserError
from ..infra.lease import store_lease
from ..infra.version import __version__
from ..store import tables
from ..store.core import Store, chunk_codecs, get_bytes, kv_store, location, put_bytes
from ..store.schema import FORMAT_VERSION, STRING_ARRAYS_V1, TargetSpec
from ..store.tokens import stream_means
from ..store.v1 import v1_header


def adapter_targets(st: Store) -> dict[str, TargetSpec]:
    """The target specs (with dimension names) the store's recorded pipeline's adapter gives, or none: a
    store without a recorded pipeline (synthetic) or of a retired adapter names them from the arrays."""
    try:
        pipe = pipeline_from_dict(st.attrs["build"]["pipeline"])
        return get_adapter(pipe.dataset.adapter).target_specs(pipe)
    except Exception:
        return {}


def _means(st: Store, lo: int, hi: int, think: list[int]) -> dict[str, np.ndarray]:
    rows = slice(lo, hi)
    return stream_means(st.read("vlm/enc", rows), st.read("vlm/ar", rows), st.read("vlm/enc_len", rows),
                        st.read("vlm/ar_len", rows), st.read("vlm/enc_ids", rows), st.read("vlm/ar_ids", rows), think)


def upgrade_store(loc, progress=lambda n=1: None) -> int:
    """Upgrade in place, holding the store's lease; returns the shards whose means this run computed (0: already v2)."""
    loc = location(loc)
    with store_lease(loc):
        return _upgrade(loc, progress)


def _upgrade(loc: str, progress) -> int:
    st = Store.open(loc)
    if st.version >= FORMAT_VERSION and not st.attrs.get("upgrading"):
        _drop_v1_strings(st)
        st = Store.open(loc, mode="r+")
        _tables_node(st)
        if "dims" not in st.attrs:  # a header from before dims: write it, recovered from the schema
            st.put_attrs(st.header.to_attrs())
        return 0
    st = Store(loc, zarr.open_group(store=kv_store(loc, read_only=False), mode="r+", zarr_format=3, use_consolidated=False))
    if not st.has("vlm/enc"):
        raise UserError(f"{loc}: a v1 store without vlm/enc cannot be upgraded; rebuild it")
    header = v1_header(st, adapter_targets(st))
    specs = header.schema()
    attrs = st.attrs
    state = attrs.get("upgrading") or {"from": int(attrs["format_version"]), "shards_done": 0}
    st.put_attrs({**attrs, "upgrading": state})  # also drops v1's consolidated metadata (now stale)
    by_name = {sp.name: sp for sp in specs}
    think = [int(i) for i in (attrs.get("special_ids") or {}).get("think", [])]
    think = think if len(think) == 2 else []
    s = st.shard_samples
    for name in [n for n in by_name if "_mean" in n]:
        if not st.has(name):
            sp = by_name[name]
            st.root.create_array(name, shape=(st.num_samples, *sp.shape), dtype=sp.dtype, chunks=(s, *sp.shape),
                                 fill_value=0, dimension_names=sp.dimension_names, compressors=chunk_codecs(True, 3))
    done = st.done_mask()
    computed = 0
    for sh in range(int(state["shards_done"]), st.num_shards):
        lo, hi = st.shard_range(sh)
        if done[lo:hi].any():
            for name, values in _means(st, lo, hi, think).items():  # through Store.write: every chunk is stored
                st.write(name, lo, values)
        computed += 1
        state = {**state, "shards_done": sh + 1}
        st.put_attrs({**st.attrs, "upgrading": state})  # progress: a rerun continues at the next shard
        progress(1)
    _write_tables(st)
    for sp in specs:
        key = f"{sp.name}/zarr.json"
        meta = json.loads(get_bytes(st.kv, key))
        meta["dimension_names"] = list(sp.dimension_names)
        put_bytes(st.kv, key, json.dumps(meta, indent=2).encode())
    final = dataclasses.replace(header, format_version=FORMAT_VERSION, thinkjepa_version=__version__,
                                upgraded_from=state["from"])
    st.put_attrs(final.to_attrs())  # the commit: from here on the store is v2
    _drop_v1_strings(Store.open(loc))
    return computed


def _write_tables(st: Store) -> None:
    col = {v: st.zarr_array(k)[:] for k, v in STRING_ARRAYS_V1.items()}
    _tables_node(st)
    put_bytes(st.kv, tables.SAMPLES, tables.encode_table(
        {"sample": np.arange(st.num_samples), **{c: col[c] for c in ("sample_id", "split", "source")}}))
    for sh in range(st.num_shards):
        lo, hi = st.shard_range(sh)
        put_bytes(st.kv, tables.shard_key(sh), tables.encode_table(
            {"sample": np.arange(lo, hi), "text": col["text"][lo:hi], "failure": col["failure"][lo:hi]}))


def _tables_node(st: Store) -> None:
    """Make `tables` the array node new stores have, keeping the Parquet files under it: a store made
    before had a group there (or, v1, nothing). Only its zarr.json is replaced: deleting the prefix
    would delete the tables."""
    meta = get_bytes(st.kv, f"{tables.NODE}/zarr.json")
    if meta is not None and json.loads(meta).get("node_type") == "array":
        return
    if meta is not None:
        sync(st.kv.delete(f"{tables.NODE}/zarr.json"))
    tables.write_node(st.root, st.num_samples, st.shard_samples, chunk_codecs(True, 3))


def _drop_v1_strings(st: Store) -> None:
    kv = kv_store(st.location, read_only=False)
    for name in STRING_ARRAYS_V1:
        sync(kv.delete_dir(name))
