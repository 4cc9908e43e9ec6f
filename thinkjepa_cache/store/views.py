"""Lazy views of a store for analysis: Dask arrays and xarray Datasets with labelled dimensions."""

from __future__ import annotations

import numpy as np

from .codec import decode
from .core import Store


def _open(store) -> Store:
    return store if isinstance(store, Store) else Store.open(store)


def dask_array(store, name: str):
    """A lazy float Dask array over one store array (one Dask chunk per shard; bf16 decoded)."""
    import dask.array as da

    st = _open(store)
    arr = st.zarr_array(name)
    d = da.from_zarr(arr, chunks=(st.shard_samples, *arr.shape[1:]))
    logical = arr.attrs.get("logical_dtype", "")
    if logical == "bfloat16":
        return d.map_blocks(decode, logical, dtype=np.float32)
    return d


def open_xarray(store, group: str):
    """One group ('vjepa', 'vlm', 'frames', 'meta', 'targets', or '' for done/failed) as an xarray
    Dataset: dimension names from the store, bf16 decoded to float32 lazily, `sample_id`/`split` as
    coordinates and `layer` labelled with the stored layer numbers."""
    import xarray as xr

    st = _open(store)
    ds = xr.open_zarr(st.location, group=group or None, zarr_format=3,
                      consolidated=False, mask_and_scale=False, decode_cf=False)
    for name, var in list(ds.data_vars.items()):
        if var.attrs.get("logical_dtype") == "bfloat16":
            ds[name] = xr.apply_ufunc(decode, var, kwargs={"logical": "bfloat16"}, dask="parallelized",
                                      output_dtypes=[np.float32], keep_attrs=True)
    coords = {"sample_id": ("sample", st.strings("sample_id")), "split": ("sample", st.strings("split"))}
    if "layer" in ds.dims:
        coords["layer"] = ("layer", np.asarray(st.header.layers, dtype=np.int64))
    return ds.assign_coords(coords)
