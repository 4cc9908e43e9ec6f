"""Per-sample strings as Parquet tables beside the arrays: Zarr v3 has no core string type, and any
Parquet reader (pandas, polars, DuckDB, Spark) opens these. `samples.parquet` (sample_id, split,
source) is written when the store is created; `shards/<shard>.parquet` (generated text, failure reason)
with each shard, before its done markers, so the same commit rule covers them."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

SAMPLES = "tables/samples.parquet"
GROUP_ATTRS = {"contents": "per-sample strings as Parquet: samples.parquet (sample, sample_id, split, source), "
                           "shards/<shard>.parquet (sample, text, failure)"}


def shard_key(shard: int) -> str:
    return f"tables/shards/{shard:05d}.parquet"


def encode_table(columns: dict) -> bytes:
    table = pa.table({k: pa.array(np.asarray(v).tolist() if k == "sample" else [str(x) for x in v],
                                  type=pa.int64() if k == "sample" else pa.string()) for k, v in columns.items()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def decode_table(raw: bytes) -> dict[str, np.ndarray]:
    t = pq.read_table(pa.BufferReader(raw))
    return {name: np.asarray(t.column(name).to_pylist(), dtype=np.int64 if name == "sample" else object)
            for name in t.column_names}
