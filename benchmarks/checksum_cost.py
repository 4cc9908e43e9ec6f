"""What the crc32c on every chunk costs a reader: whole-shard reads of a paper-size raw latent array
(vjepa/past: 16 steps x 256 patches x 1024 dims, bf16 bits, 8 samples a shard) with and without the
checksum codec, alternating rounds, from the page cache. Prints the read rates and their ratio.

    python benchmarks/checksum_cost.py [--shards 6] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
import zarr

from thinkjepa_cache.store.core import chunk_codecs


def make(path: str, checksum: bool, shards: int, per: int, shape: tuple[int, ...]) -> zarr.Array:
    codecs = chunk_codecs(False, 3) if checksum else None  # raw + crc32c (what the store writes), or raw only
    arr = zarr.create_array(path, shape=(shards * per, *shape), dtype="uint16", chunks=(1, *shape),
                            shards=(per, *shape), compressors=codecs, fill_value=0)
    rng = np.random.default_rng(0)
    for sh in range(shards):
        arr[sh * per:(sh + 1) * per] = rng.integers(0, 2 ** 16, (per, *shape), dtype=np.uint16)
    return arr


def read_all(arr: zarr.Array, per: int) -> float:
    t0 = time.perf_counter()
    for lo in range(0, arr.shape[0], per):
        arr[lo:lo + per]
    return arr.nbytes / (time.perf_counter() - t0) / 1e6  # MB/s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shards", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    shape, per = (16, 256, 1024), 8
    with tempfile.TemporaryDirectory() as tmp:
        raw = make(f"{tmp}/raw.zarr", False, a.shards, per, shape)
        crc = make(f"{tmp}/crc.zarr", True, a.shards, per, shape)
        read_all(raw, per), read_all(crc, per)  # warm the page cache
        rates = {"raw": [], "crc32c": []}
        for _ in range(a.rounds):
            rates["raw"].append(read_all(raw, per))
            rates["crc32c"].append(read_all(crc, per))
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(f"{a.shards} shards x {per} samples x {np.prod(shape) * 2 / 1e6:.1f} MB, median of {a.rounds} alternating rounds")
    print(f"raw          {med['raw']:8.0f} MB/s")
    print(f"raw + crc32c {med['crc32c']:8.0f} MB/s")
    print(f"read rate with the checksum / without: {med['crc32c'] / med['raw']:.3f}")


if __name__ == "__main__":
    main()
