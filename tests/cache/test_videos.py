"""Your own videos: a folder of clips of mixed sizes, frame rates and containers with a labels CSV goes
through `build --dataset videos`, `fit`, `eval` and `predict --videos`, the README-style commands."""

from __future__ import annotations

import csv
import json

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from thinkjepa_cache.datasets.videos import VideosAdapter
from thinkjepa_cache.formats.video import write_mp4

from conftest import run_main

pytestmark = [pytest.mark.integration, pytest.mark.lowest]  # version-sensitive APIs: CI runs these on the oldest versions too


def clip(path, n: int, size: tuple[int, int], fps: int, seed: int) -> None:
    frames = np.random.default_rng(seed).integers(0, 255, (n, *size, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mp4":
        write_mp4(path, frames, fps, lossless=True)
        return
    with av.open(str(path), "w", format="matroska") as c:  # another container: h264 in Matroska
        s = c.add_stream("libx264", rate=fps, options={"qp": "0", "bf": "0"})
        s.width, s.height, s.pix_fmt = size[1], size[0], "yuv420p"
        for img in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    root = tmp_path_factory.mktemp("videos") / "clips"
    shapes = [((32, 32), 30, ".mp4"), ((48, 64), 24, ".mp4"), ((32, 48), 25, ".mkv"), ((64, 32), 30, ".mp4")]
    rows = []
    for i in range(12):
        size, fps, ext = shapes[i % 4]
        rel = f"{'kitchen' if i % 2 else 'garage'}/clip{i:02d}{ext}"
        clip(root / rel, 40 + 4 * (i % 3), size, fps, i)
        rows.append({"path": rel, "label": i % 2, "split": "test" if i >= 9 else ""})
    clip(root / "short/tiny.mp4", 10, (32, 32), 30, 99)  # too short for the protocol: a recorded failure
    rows.append({"path": "short/tiny.mp4", "label": 1, "split": ""})
    with open(root / "labels.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["path", "label", "split"])
        w.writeheader()
        w.writerows(rows)
    new = root.parent / "new"  # clips the run has never seen, no labels
    for i in range(3):
        clip(new / f"n{i}.mp4", 44, (40, 40), 30, 200 + i)
    return root, new


def test_the_walk_reads_the_table(clips):
    root, _ = clips
    rows = VideosAdapter().walk(root)
    assert len(rows) == 13 and {r["video"].rsplit(".", 1)[1] for r in rows} == {"mp4", "mkv"}
    by = {r["video"]: r for r in rows}
    assert by["kitchen/clip01.mp4"]["label"] == 1 and by["garage/clip00.mp4"]["group"] == "garage"
    assert by["kitchen/clip09.mp4"]["split"] == "test" and by["kitchen/clip01.mp4"]["split"] == ""


def test_bad_tables_are_one_line(tmp_path, capsys):
    from thinkjepa_cache.cli import main

    root = tmp_path / "v"
    clip(root / "a.mp4", 40, (32, 32), 30, 0)
    for text, msg in (("path,label\nb.mp4,1\n", "1 listed clip(s) not found"), ("clip,label\na.mp4,1\n", "needs a 'path' column"),
                      ("path,label\na.mp4,2\n", "label must be 0 or 1"), ("path,split\na.mp4,dev\n", "split must be train, val or test")):
        (root / "labels.csv").write_text(text)
        code, out, err = run_main(main, ["manifest", "--dataset", "videos", "--root", str(root)], capsys)
        assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err


def test_own_videos_build_fit_eval_and_predict_from_new_clips(clips, tmp_path, capsys, tiny_models):
    from thinkjepa_cache.cli import main as cache
    from thinkjepa_train.cli import main as train

    root, new = clips
    store = tmp_path / "videos.zarr"
    code, out, err = run_main(cache, ["manifest", "--dataset", "videos", "--root", str(root)], capsys)
    assert code == 0, err
    code, out, err = run_main(cache, ["build", "--dataset", "videos", "--root", str(root), "--models", "tiny", "--store",
                                      str(store), "--no-progress", "--decode-workers", "0"], capsys)
    assert code == 3 and "short/tiny: clip has 10 frames" in out + err  # the one short clip, recorded with its reason
    run = tmp_path / "run"
    code, out, err = run_main(train, ["fit", "--store", str(store), "--out", str(run), "--epochs", "2", "--dim", "32",
                                      "--depth", "2", "--heads", "2", "--no-progress"], capsys)
    assert code == 0, err
    code, out, err = run_main(train, ["eval", "--run", str(run), "--split", "test"], capsys)
    assert code == 0, err
    assert json.loads((run / "eval-test.json").read_text())["samples"] == 3
    # the new clips: predict --videos builds their store in-process, then predicts ...
    code, out, err = run_main(train, ["predict", "--run", str(run), "--videos", str(new), "--models", "tiny",
                                      "--out", str(tmp_path / "p.parquet")], capsys)
    assert code == 0, err
    got = pq.read_table(tmp_path / "p.parquet").to_pydict()
    assert got["sample_id"] == ["n0", "n1", "n2"] and got["label"] == [-1, -1, -1]
    # ... equal to building a store of those clips and predicting from it
    (new / "labels.csv").write_text("path,label,split\nn0.mp4,0,test\nn1.mp4,1,test\nn2.mp4,0,test\n")
    other = tmp_path / "new.zarr"
    code, out, err = run_main(cache, ["build", "--dataset", "videos", "--root", str(new), "--models", "tiny", "--store",
                                      str(other), "--no-progress", "--decode-workers", "0"], capsys)
    assert code == 0, err
    code, out, err = run_main(train, ["predict", "--run", str(run), "--store", str(other), "--split", "test",
                                      "--out", str(tmp_path / "q.parquet")], capsys)
    assert code == 0, err
    want = pq.read_table(tmp_path / "q.parquet").to_pydict()
    assert want["sample_id"] == got["sample_id"]
    np.testing.assert_allclose(got["prob"], want["prob"], rtol=1e-5, atol=1e-6)
    (new / "labels.csv").unlink()
    code, out, err = run_main(train, ["predict", "--run", str(run), "--videos", str(new / "n0.mp4"), "--models", str(tmp_path)],
                              capsys)
    assert code == 2 and "expected model folders" in err
    # other models than the ones that built the run's store: one line, before any clip is read
    import shutil

    from safetensors.torch import load_file, save_file

    from thinkjepa_cache.encoders.tiny import make_tiny_models

    vj, qw = make_tiny_models()
    other = tmp_path / "other"
    shutil.copytree(vj, other / "vjepa")
    shutil.copytree(qw, other / "vlm")
    weights = next((other / "vjepa").glob("*.safetensors"))
    tensors = load_file(str(weights))
    first = next(iter(tensors))
    tensors[first] = tensors[first] + 1.0  # a different V-JEPA
    save_file(tensors, str(weights), metadata={"format": "pt"})
    code, out, err = run_main(train, ["predict", "--run", str(run), "--videos", str(new), "--models", str(other)], capsys)
    assert code == 2 and "the run's store was built with vjepa" in err and len(err.strip().splitlines()) == 1, err


def test_numeric_targets_from_the_table(tmp_path):
    from dataclasses import replace

    from thinkjepa_cache.datasets import resolve_pipeline
    from thinkjepa_cache.infra.errors import SampleError

    root = tmp_path / "v"
    clip(root / "a.mp4", 40, (32, 32), 30, 0)
    clip(root / "b.mp4", 40, (32, 32), 30, 1)
    (root / "labels.csv").write_text("path,label,speed\na.mp4,1,2.5\nb.mp4,0,\n")
    pipe = resolve_pipeline("videos")
    pipe = replace(pipe, dataset=replace(pipe.dataset, targets=["speed"]))
    ad = VideosAdapter()
    assert set(ad.target_specs(pipe)) == {"speed", "contact"}
    rows = {r["video"]: r for r in ad.walk(root)}
    out = ad.targets(rows["a.mp4"], root, None, pipe)
    assert float(out["speed"]) == 2.5 and int(out["contact"]) == 1
    with pytest.raises(SampleError, match="no numeric 'speed'"):
        ad.targets(rows["b.mp4"], root, None, pipe)
