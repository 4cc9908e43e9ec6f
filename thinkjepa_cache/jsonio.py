"""Strict JSON for every reader: NaN and infinities (e.g. the AUC of a one-class split) become null."""

from __future__ import annotations

import math


def json_safe(obj):
    """obj with every non-finite float replaced by None, recursively through dicts and lists."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj
