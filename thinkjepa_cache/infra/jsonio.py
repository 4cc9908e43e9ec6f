"""Strict JSON for every reader: NaN and infinities (e.g. the AUC of a one-class split) become null."""

from __future__ import annotations

import contextlib
import json
import math
import os
import uuid


def json_safe(obj):
    """obj with every non-finite float replaced by None, recursively through dicts and lists."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def atomic_write(path, data: bytes | str) -> None:
    """Write a file by rename from a temporary name unique to this process and call (`atomic_path`), so
    two writers never share a temporary file and a reader sees the old file or the new one, never half."""
    try:
        with atomic_path(path) as tmp:
            if isinstance(data, str):
                tmp.write_text(data)
            else:
                tmp.write_bytes(data)
    except OSError as e:
        e.filename = e.filename or str(path)  # a failed write() names no file; say which one it was
        raise


def write_json(path, obj) -> None:
    """obj as strict, indented JSON (json_safe), written atomically: what a run folder's records are."""
    atomic_write(path, json.dumps(json_safe(obj), indent=1, allow_nan=False) + "\n")


@contextlib.contextmanager
def atomic_path(path):
    """A temporary path beside `path` for a writer that wants a file name (matplotlib, pyarrow, csv);
    renamed onto `path` when the block ends without error, removed otherwise: a reader sees the old
    file or the new one, never half of one."""
    from pathlib import Path

    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
