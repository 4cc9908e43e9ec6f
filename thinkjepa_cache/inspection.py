"""Read-only views of a store: info (sizes, provenance), verify (committed samples sane), inspect (Dask)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .store import Store, dask_array


def _disk_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and p.name != "zarr.json")


def store_info(path: Path) -> str:
    st = Store.open(Path(path))
    done, failures = st.done_mask(), st.failures()
    a = st.attrs
    lines = [f"{path}: {a['format']} v{a['format_version']}, dataset {a.get('dataset')}, task {a.get('task')}",
             f"samples: {st.num_samples} total, {int(done.sum())} done, {len(failures)} failed, "
             f"{st.num_samples - int(done.sum()) - len(failures)} pending; shard {st.shard_samples} samples",
             f"models: {json.dumps(a.get('models'))}",
             f"layers: {a.get('layers')}  prompt: {a.get('prompt')!r}  dtype: {a.get('dtype')}",
             f"created {a.get('created')} by thinkjepa {a.get('package_version')}", "arrays:"]
    rows = []
    for name, arr in st.arrays().items():
        disk = _disk_bytes(st.path / name)
        raw = int(np.prod(arr.shape)) * arr.dtype.itemsize if arr.dtype.kind not in "OTU" else 0
        logical = arr.attrs.get("logical_dtype", "")
        dtype = "string" if arr.dtype.kind in "OTU" else str(arr.dtype) + (f" ({logical})" if logical else "")
        rows.append((name, str(arr.shape), dtype, f"{disk / 1e6:.3f} MB", f"{raw / disk:.2f}x" if disk and raw else "-"))
    widths = [max(len(r[k]) for r in rows) for k in range(5)]  # columns as wide as their longest entry
    for r in rows:
        lines.append("  " + "  ".join(c.ljust(w) if k < 3 else c.rjust(w) for k, (c, w) in enumerate(zip(r, widths))))
    for i, r in sorted(failures.items())[:20]:
        lines.append(f"failed [{i}] {r}")
    return "\n".join(lines)


def verify_store(path: Path) -> tuple[list[str], int]:
    """(problems, samples checked). Reads every committed sample of every per-sample array."""
    st = Store.open(Path(path))
    problems: list[str] = []
    done = st.done_mask()
    idx = np.flatnonzero(done)
    n = st.num_samples
    arrays = st.arrays()
    for name, arr in arrays.items():
        if arr.shape[0] != n:
            problems.append(f"{name}: first axis {arr.shape[0]} != num_samples {n}")
    problems += st.integrity_problems(["vjepa/past", "vjepa/future", "vlm/enc", "vlm/ar", "done"])
    enc_len = st.read("vlm/enc_len", slice(None))
    ar_len = st.read("vlm/ar_len", slice(None))
    for i in idx:
        for name, arr in arrays.items():
            if arr.dtype.kind in "OTU" or name in ("done", "failed"):
                continue
            try:
                x = st.read(name, int(i))
            except Exception as e:  # a missing or corrupt chunk
                problems.append(f"sample {i} {name}: unreadable ({type(e).__name__}: {e})")
                continue
            if x.dtype.kind == "f" and not np.isfinite(x).all():
                problems.append(f"sample {i} {name}: non-finite values")
        if not 0 < enc_len[i] <= arrays["vlm/enc"].shape[2] or not 0 < ar_len[i] <= arrays["vlm/ar"].shape[2]:
            problems.append(f"sample {i}: token lengths out of range (enc {enc_len[i]}, ar {ar_len[i]})")
        b = st.read("frames/boundary", int(i))
        if st.read("frames/past", int(i)).max() >= b or st.read("frames/vlm", int(i)).max() >= b:
            problems.append(f"sample {i}: past or VLM frame indices reach the boundary {b} (leakage)")
    return problems, len(idx)


def inspect_text(path: Path) -> str:
    st = Store.open(Path(path))
    lines = [f"# {path}: open any array lazily as floats (bf16 decoded) with the helper:",
             "from thinkjepa_cache.store import dask_array",
             f"past = dask_array('{path}', 'vjepa/past')   # then e.g. past[:8].mean().compute()", "",
             "# or with Dask directly (bf16 arrays come back as uint16 bits):",
             "import dask.array as da, zarr",
             f"raw = da.from_zarr(zarr.open_group('{path}', mode='r')['vjepa/past'])", "", "# arrays:"]
    for name, arr in st.arrays().items():
        if arr.dtype.kind in "OTU":
            lines.append(f"{name:18s} {arr.shape} text")
            continue
        d = dask_array(st, name)
        lines.append(f"{name:18s} {d.shape} {d.dtype} chunks={d.chunksize}")
    return "\n".join(lines)
