"""Per-sample strings as Parquet tables beside the arrays: Zarr v3 has no core string type, and any
Parquet reader (pandas, polars, DuckDB, Spark) opens these. `samples.parquet` (sample_id, split,
source) is written when the store is created; `shards/<shard>.parquet` (generated text, failure reason)
with each shard, before its done markers, so the same commit rule covers them.

The `tables` node itself is a Zarr array, not a group: int32 [sample], the shard whose table holds each
sample's text. Zarr readers never list an array's keys, so a full zarr-python traversal (`tree()`,
`members(max_depth=None)`) passes the Parquet files quietly instead of warning once per file, and the
files keep their plain paths for pandas. Its chunk is `tables/c/0`, beside the files."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..infra.errors import CorruptData

NODE = "tables"
SAMPLES = "tables/samples.parquet"
NODE_ATTRS = {"contents": "per-sample strings as Parquet under this prefix: samples.parquet (sample, sample_id, "
                          "split, source), shards/<shard>.parquet (sample, text, failure); this array: the shard of "
                          "each sample"}


def write_node(root, num_samples: int, shard_samples: int, compressors: list) -> None:
    """The `tables` array node (see the module docstring); the Parquet files under it are left as they are."""
    import zarr

    arr = root.create_array(NODE, shape=(num_samples,), dtype="int32", chunks=(max(1, num_samples),), fill_value=-1,
                            compressors=compressors, dimension_names=("sample",), attributes=NODE_ATTRS)
    with zarr.config.set({"array.write_empty_chunks": True}):
        arr[:] = np.arange(num_samples, dtype=np.int32) // shard_samples


def shard_key(shard: int) -> str:
    return f"tables/shards/{shard:05d}.parquet"


def encode_table(columns: dict) -> bytes:
    table = pa.table({k: pa.array(np.asarray(v).tolist() if k == "sample" else [str(x) for x in v],
                                  type=pa.int64() if k == "sample" else pa.string()) for k, v in columns.items()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, write_page_checksum=True)  # a CRC per page: a flipped bit is found on read
    return sink.getvalue().to_pybytes()


def decode_table(raw: bytes, where: str = "table") -> dict[str, np.ndarray]:
    """The table's columns; a file that does not parse or fails a page checksum is CorruptData naming it
    (tables written before page checksums read as before)."""
    try:
        t = pq.read_table(pa.BufferReader(raw), page_checksum_verification=True)
        return {name: np.asarray(t.column(name).to_pylist(), dtype=np.int64 if name == "sample" else object)
                for name in t.column_names}
    except (pa.ArrowException, OSError, ValueError) as e:
        reason = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        raise CorruptData(f"{where}: damaged ({reason}); run `thinkjepa-cache verify` and rebuild", reason) from None
