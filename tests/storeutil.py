"""Helpers for tests that compare stores or need a format v1 store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zarr

from thinkjepa_cache.store import Store

COLUMNS = ("sample_id", "split", "source", "text", "failure")


def contents(loc) -> dict[str, np.ndarray]:
    """Every array (as stored values) and every per-sample string column of a store."""
    st = Store.open(loc)
    out = {name: np.asarray(st.zarr_array(name)[:]) for name in st.array_names()}
    out.update({f"table:{c}": st.strings(c) for c in COLUMNS})
    return out


def assert_same(a: dict, b: dict, skip=()) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if k not in skip:
            assert np.array_equal(a[k], b[k]), k


def to_v1(path: Path) -> None:
    """Rewrite a local v2 store in the layout format v1 wrote (what thinkjepa 0.1 before store v2 made):
    no cached means, per-sample strings as zarr-python string arrays, no dimension names, no schema,
    consolidated metadata. Lets the tests exercise v1 reading and `upgrade` on a real v1 layout."""
    import shutil
    import warnings

    st = Store.open(str(path))
    cols = {c: st.strings(c) for c in COLUMNS}
    attrs = st.attrs
    for name in [n for n in st.array_names() if "_mean" in n]:
        shutil.rmtree(path / name)
    shutil.rmtree(path / "tables")
    for meta_file in path.rglob("zarr.json"):
        meta = json.loads(meta_file.read_text())
        meta.pop("dimension_names", None)
        meta_file.write_text(json.dumps(meta))
    g = zarr.open_group(str(path), mode="r+", zarr_format=3, use_consolidated=False)
    s = attrs["shard_samples"]
    for name, col in (("meta/sample_id", "sample_id"), ("meta/split", "split"), ("meta/source", "source"),
                      ("vlm/text", "text"), ("failure", "failure")):
        arr = g.create_array(name, shape=(attrs["num_samples"],), chunks=(s,), dtype=str, fill_value="")
        arr[:] = np.asarray(cols[col], dtype=object)
    v1 = {k: v for k, v in attrs.items() if k not in ("schema", "thinkjepa_version", "means", "attrs_sha256")}
    v1.update(format_version=1, package_version="0.1.0", thinkjepa_version="0.1.0")
    from thinkjepa_cache.store.core import fingerprint

    g.attrs.put({**v1, "attrs_sha256": fingerprint(v1)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        zarr.consolidate_metadata(str(path))


def sigkill_mid_build(cmd: list[str], loc, samples: int = 24, timeout: float = 180) -> int:
    """Start a build, SIGKILL it once some but not all samples are committed; returns the killed pid."""
    import os
    import signal
    import subprocess
    import time

    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=os.environ.copy())
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            if 0 < Store.open(str(loc)).done_mask().sum() < samples:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                return proc.pid
        except Exception:  # not created yet
            pass
        time.sleep(0.05)
    proc.wait()
    raise AssertionError("the build finished before it could be killed")
