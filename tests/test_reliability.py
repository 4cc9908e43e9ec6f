"""Bad input and tampered stores: odd and variable-frame-rate videos build, edited or holed stores stop
both `verify` and the trainer with a clear message."""

from __future__ import annotations

import fractions
import json
import shutil

import av
import numpy as np
import pytest
import zarr

from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.store import FORMAT_VERSION, Store
from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.data.samples import StoreData

pytestmark = pytest.mark.integration


def write_video(path, n: int, size: tuple[int, int], pix_fmt: str = "yuv420p", vfr: bool = False) -> None:
    h, w = size
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = w, h, pix_fmt
        if vfr:
            s.codec_context.time_base = fractions.Fraction(1, 1000)
        t = 0
        for i in range(n):
            f = av.VideoFrame.from_ndarray(np.random.default_rng(i).integers(0, 255, (h, w, 3), dtype=np.uint8), format="rgb24")
            if vfr:  # frames 20 ms and 50 ms apart, alternating
                f.pts, f.time_base = t, fractions.Fraction(1, 1000)
                t += 20 if i % 2 else 50
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def test_odd_resolution_and_variable_frame_rate_videos_build(sim_root, tmp_path, cache_cli):
    root = tmp_path / "odd"
    shutil.copytree(sim_root, root)
    vids = root / "Roll" / "mp4s-redyellow"
    write_video(vids / "roll_0000.mp4", 48, (47, 63), pix_fmt="yuv444p")  # odd height and width
    write_video(vids / "roll_0001.mp4", 48, (64, 64), vfr=True)
    store = tmp_path / "odd.zarr"
    code, out, err = cache_cli("build", "--dataset", "physion-sim", "--root", root, "--store", store, "--no-progress",
                               "--decode-workers", "0")
    assert code == 0, out + err
    st = Store.open(store)
    ids = st.strings("sample_id").tolist()
    for sid in ("Roll/roll_0000", "Roll/roll_0001"):
        i = ids.index(sid)
        assert st.done_mask()[i]
        assert np.isfinite(st.read("vjepa/past", i)).all() and np.isfinite(st.read("vlm/enc", i)).all()
    assert abs(float(st.read("meta/fps", ids.index("Roll/roll_0001"))) - 30) > 1  # the average rate of the VFR file
    assert cache_cli("verify", store)[0] == 0


@pytest.fixture
def tampered(sim_store, tmp_path):
    def copy(name):
        path = tmp_path / name
        shutil.copytree(sim_store, path)
        return path

    return copy


def test_edited_attributes_stop_verify_and_the_trainer(tampered, cache_cli):
    bad = tampered("edited.zarr")
    g = zarr.open_group(str(bad), mode="r+")
    g.attrs["layers"] = [0, 1, 2, 3, 4, 5, 6, 7]  # someone "fixed" the layer list by hand
    code, out, _ = cache_cli("verify", bad)
    assert code == 1 and "attributes were edited" in out
    with pytest.raises(UserError, match="attributes were edited"):
        StoreData(TrainConfig(store=str(bad)))


def test_a_missing_chunk_stops_the_trainer(tampered):
    bad = tampered("holes.zarr")
    shard = next((bad / "vlm" / "enc" / "c").iterdir())
    shutil.rmtree(shard)
    with pytest.raises(UserError, match="vlm/enc: shard . .* missing from the store.*thinkjepa-cache verify"):
        StoreData(TrainConfig(store=str(bad), conditioning="xattn"))
    StoreData(TrainConfig(store=str(bad)))  # film reads the cached means, not vlm/enc
    StoreData(TrainConfig(store=str(bad), conditioning="none"))  # the baseline reads no VLM array


def test_a_newer_store_version_stops_the_trainer(tampered):
    bad = tampered("newer.zarr")
    meta = json.loads((bad / "zarr.json").read_text())
    meta["attributes"]["format_version"] = FORMAT_VERSION + 1
    (bad / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match="newer than this thinkjepa supports"):
        StoreData(TrainConfig(store=str(bad)))
