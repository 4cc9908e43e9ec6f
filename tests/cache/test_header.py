"""The store header: one typed object written by the build and the synthetic store, read strictly by
every reader; the trainer takes its shapes from it, not from the arrays."""

from __future__ import annotations

import dataclasses
import json

import pytest

from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.store import Store, StoreHeader
from thinkjepa_cache.store.header import dims_from_schema
from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.data.samples import StoreData
from thinkjepa_train.data.synthetic import write_synthetic_store

pytestmark = pytest.mark.integration


@pytest.fixture
def store16(tmp_path):
    return write_synthetic_store(tmp_path / "store16.zarr", n=16)


def rewrite_header(path, edit) -> None:
    """Change a store's root attributes as a hand edit or another writer would (the hash kept valid)."""
    st = Store.open(path, mode="r+")
    attrs = st.attrs
    edit(attrs)
    st.put_attrs(attrs)


def test_the_built_header_reads_back_equal_and_describes_the_arrays(sim_store):
    st = Store.open(sim_store)
    h = st.header
    assert StoreHeader.from_attrs(h.to_attrs(), "x") == h
    assert (h.dataset, h.task, h.num_samples, h.shard_samples) == ("physion-sim", "contact", 24, 8)
    for sp in h.schema():  # every array as the header's dims say
        assert st.shape(sp.name) == (h.num_samples, *sp.shape), sp.name
    assert h.layers == tuple(st.attrs["layers"]) and h.frames_per_step * h.dims.past_steps == h.dims.past_frames
    s = h.sampling  # the recorded protocol, typed
    assert (s.past_frames, s.future_frames, s.vlm_frames) == (h.dims.past_frames, h.dims.future_frames, h.dims.vlm_frames)
    assert h.pipeline.dataset.name == "physion-sim"


@pytest.mark.parametrize("edit, says", [
    (lambda a: a.update(colour="red"), "the store header has unknown key 'colour': written by a newer thinkjepa?"),
    (lambda a: a.pop("task"), "the store header lacks 'task'"),
    (lambda a: a["dims"].update(patches=9), "the store header's schema does not follow from its dims"),
    (lambda a: a["dims"].update(tubelets=2), "malformed (KeyError: 'dims.tubelets is not a StoreDims field')"),
])
def test_an_unknown_missing_or_inconsistent_key_stops_every_reader_with_one_line(store16, cache_cli, edit, says, tmp_path):
    rewrite_header(store16, edit)
    for args in (["info", store16], ["verify", store16]):
        code, out, err = cache_cli(*args)
        assert code == 2 and says in err and len(err.strip().splitlines()) == 1, (args, err)
    with pytest.raises(UserError, match="store header"):
        StoreData(TrainConfig(store=store16))


def test_a_header_from_before_dims_is_recovered_exactly_and_upgrade_writes_it(store16, cache_cli):
    st = Store.open(store16)
    dims, layout = st.header.dims, StoreData(TrainConfig(store=store16)).layout
    assert dims_from_schema(st.attrs["schema"]) == dims  # every field of dims shows in the schema
    rewrite_header(store16, lambda a: a.pop("dims"))
    assert Store.open(store16).header.dims == dims and StoreData(TrainConfig(store=store16)).layout == layout
    code, _, err = cache_cli("upgrade", store16, "--no-progress")
    assert code == 0, err
    assert Store.open(store16).attrs["dims"] == st.attrs["dims"]


def test_the_trainer_takes_shapes_from_the_header_never_from_the_arrays(store16, monkeypatch):
    layout = StoreData(TrainConfig(store=store16, task="rollout")).layout

    def no_shapes(self, name):
        raise AssertionError(f"the trainer read the shape of {name}")

    monkeypatch.setattr(Store, "shape", no_shapes)
    for task in ("contact", "trajectory", "rollout"):
        StoreData(TrainConfig(store=store16, task=task))
    assert StoreData(TrainConfig(store=store16, task="rollout")).layout == layout
    assert layout.action_dim == 2 * 4 and layout.joints == 4  # from the header's targets: 2 frames x 4, 4 joints


def test_the_synthetic_store_writes_the_same_kind_of_header(store16):
    assert Store.open(store16).header.sampling is None  # no pipeline built it
    attrs = Store.open(store16).attrs
    assert {f.name for f in dataclasses.fields(StoreHeader)} - {"upgraded_from"} <= set(attrs)
    assert json.loads(json.dumps(attrs)) == attrs  # JSON types only
