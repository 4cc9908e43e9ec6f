"""Reading a format v1 store, which recorded no schema: its header and dims from its arrays' shapes, the
one place shapes are read that way. `thinkjepa-cache upgrade` (thinkjepa_cache/tools/upgrade.py) rewrites it as v2."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..infra.errors import UserError
from .header import StoreHeader
from .schema import StoreDims, TargetSpec

if TYPE_CHECKING:
    from .core import Store


def _targets(st: "Store", specs: dict[str, TargetSpec]) -> dict[str, TargetSpec]:
    """The v1 store's targets with the dimension names of `specs` (the adapter's, when upgrading) where the
    shapes agree, else names made from the array's own name (unique, so xarray never sees a size clash)."""
    names = [n for n in st.array_names() if n.startswith("targets/")]
    out = {}
    for n in names:
        key, shape, dtype = n.split("/", 1)[1], st.shape(n)[1:], st.on_disk(n)[0]
        t = specs.get(key)
        out[key] = t if t is not None and tuple(t.shape) == shape and t.dtype == dtype else \
            TargetSpec(shape, dtype, tuple(f"{key}_{k}" for k in range(1, len(shape) + 1)))
    return out


def v1_dims(st: "Store", specs: dict[str, TargetSpec] | None = None) -> StoreDims:
    """The dims of a v1 store, which recorded no schema: from its arrays' shapes (it always kept the tokens)."""
    past, fut, enc, ar = (st.shape(n) for n in ("vjepa/past", "vjepa/future", "vlm/enc", "vlm/ar"))
    vision = (st.shape("vlm/vision")[1], st.shape("vlm/deepstack")[1]) if st.has("vlm/vision") else None
    think = (st.attrs.get("special_ids") or {}).get("think", [])
    return StoreDims(past[1], fut[1], past[2], past[3], enc[1], enc[3], enc[2], ar[2],
                     st.shape("frames/past")[1], st.shape("frames/future")[1], st.shape("frames/vlm")[1],
                     logical_dtype=st.on_disk("vjepa/past")[1] or st.on_disk("vjepa/past")[0],
                     keep_tokens=True, span_means=len(think) == 2, vision=vision, targets=_targets(st, specs or {}))


def v1_header(st: "Store", specs: dict[str, TargetSpec] | None = None) -> StoreHeader:
    """A v1 store's header: its recorded keys, dims from its arrays (v1_dims; target dimension names from
    `specs`, the adapter's, where given)."""
    a = st.attrs
    try:
        return StoreHeader(a["dataset"], a["task"], v1_dims(st, specs), int(a["num_samples"]), int(a["shard_samples"]),
                           tuple(int(x) for x in a["layers"]), a["prompt"], a["models"], a["special_ids"], a["build"],
                           format_version=int(a["format_version"]),
                           thinkjepa_version=a.get("thinkjepa_version") or a["package_version"], created=a["created"])
    except KeyError as e:
        raise UserError(f"{st.location}: the v1 store header lacks {e.args[0]!r}; rebuild the store") from None
