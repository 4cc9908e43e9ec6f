"""The store package: the schema (one home for every array's shape, dtype and dimension names), the
Zarr reader/writer, per-sample string tables, lazy views, the typed header and the reading of format v1 stores (thinkjepa_cache/tools/upgrade.py rewrites them as v2). Stage two imports
stage one's data only through here."""

from .codec import decode, encode, to_tensor
from .core import Store, absolute, config_difference, copy, delete, exists, fingerprint, is_url, location
from .header import StoreHeader
from .schema import FORMAT, FORMAT_VERSION, ArraySpec, StoreDims, TargetSpec, storage_dtype, store_schema
from .tokens import stream_means, thinking_span
from .views import dask_array, open_xarray

__all__ = ["ArraySpec", "FORMAT", "FORMAT_VERSION", "Store", "StoreDims", "StoreHeader", "TargetSpec", "absolute", "config_difference", "copy",
           "dask_array", "decode", "delete", "encode", "exists", "fingerprint", "is_url", "location", "open_xarray", "storage_dtype",
           "store_schema", "stream_means", "thinking_span", "to_tensor"]
