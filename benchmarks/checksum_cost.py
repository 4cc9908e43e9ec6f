"""What the crc32c on every chunk costs a reader: whole-shard reads of a paper-size raw latent array
(vjepa/past: 16 steps x 256 patches x 1024 dims, bf16 bits, 8 samples a shard) with and without the
checksum codec, alternating rounds, from the page cache, and the checksum's own rate. Prints the read
rates, their ratio, and the share of a raw read's time the checksum can take at most.

    python benchmarks/checksum_cost.py [--shards 6] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import google_crc32c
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
        for k in range(a.rounds):  # alternating which goes first, so neither always reads a cold allocator
            order = (("raw", raw), ("crc32c", crc)) if k % 2 == 0 else (("crc32c", crc), ("raw", raw))
            for name, arr in order:
                rates[name].append(read_all(arr, per))
    med = {k: statistics.median(v) for k, v in rates.items()}
    buf = np.random.default_rng(1).integers(0, 256, 64 << 20, dtype=np.uint8).tobytes()
    t0 = time.perf_counter()
    for _ in range(5):
        google_crc32c.value(buf)
    crc_rate = 5 * len(buf) / (time.perf_counter() - t0) / 1e6  # MB/s of the checksum alone
    print(f"{a.shards} shards x {per} samples x {np.prod(shape) * 2 / 1e6:.1f} MB, median of {a.rounds} alternating rounds")
    for name in ("raw", "crc32c"):
        lo, hi = min(rates[name]), max(rates[name])
        print(f"{'raw' if name == 'raw' else 'raw + crc32c':13s}{med[name]:8.0f} MB/s (rounds {lo:.0f}-{hi:.0f})")
    print(f"crc32c alone ({google_crc32c.implementation}): {crc_rate:.0f} MB/s, i.e. at most "
          f"{100 * med['raw'] / crc_rate:.1f}% of a raw read's time")
    print(f"read rate with the checksum / without: {med['crc32c'] / med['raw']:.3f}")


if __name__ == "__main__":
    main()
