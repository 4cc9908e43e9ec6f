"""Seeing predictions: `render` videos (frame counts, joints at the pixels the stored intrinsics give,
worst-first ranking), the per-frame curves in eval and rollout, and the `inspect --sample` audit."""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pytest

from thinkjepa_cache.cli import main as cache_main
from thinkjepa_cache.store import Store
from thinkjepa_train.cli import main as train_main

from conftest import run_main
from datautil import build, small_egodex_store, small_pipeline
from test_datasets import bair_trajectory, tfrecord

pytestmark = pytest.mark.integration

SIZE = (96, 128)  # h, w of the EgoDex clips here


class _Quiet:
    def readouterr(self):
        return type("Captured", (), {"out": "", "err": ""})()


def cli(main, *args, capsys=None):
    return run_main(main, [str(a) for a in args], capsys or _Quiet())


def decode(path: Path) -> np.ndarray:
    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


@pytest.fixture(scope="module")
def egodex(tmp_path_factory, tiny_models):
    """An EgoDex store whose joints are all in view of the camera, and a run trained on it."""
    tmp = tmp_path_factory.mktemp("render")
    root, store = small_egodex_store(tmp, lambda *a: cli(cache_main, *a), size=SIZE, in_view=True)
    run = tmp / "run"
    code, _, err = cli(train_main, "fit", "--store", store, "--out", run, "--epochs", 1, "--batch-size", 4, "--dim", 32,
                       "--depth", 1, "--heads", 2, "--eval-split", "test", "--no-progress")
    assert code == 0, err
    return root, store, run


def expected_pixels(store: Path, i: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Where the true joints of sample i must land in the render, computed here from the stored
    camera-frame joints and intrinsics (ARKit axes): [T, J, 2] output pixels and a mask of those inside."""
    st = Store.open(store)
    k = st.read("targets/intrinsics", i).astype(np.float64)
    p = st.read("targets/trajectory_camera", i).astype(np.float64)  # [T, J, 3]
    u = k[0, 0] * p[..., 0] / -p[..., 2] + k[0, 2]
    v = k[1, 1] * -p[..., 1] / -p[..., 2] + k[1, 2]
    h, w = SIZE
    scale_x, scale_y = width / w, (round(h * width / w / 4) * 4) / h
    out = np.stack([(u + 0.5) * scale_x - 0.5, (v + 0.5) * scale_y - 0.5], -1)
    inside = (out[..., 0] > 3) & (out[..., 0] < width - 4) & (out[..., 1] > 3) & (out[..., 1] < h * scale_y - 4)
    return out, inside


def test_trajectory_render_draws_the_true_joints_where_the_intrinsics_put_them(egodex, tmp_path, capsys):
    root, store, run = egodex
    out = tmp_path / "render"
    code, stdout, err = cli(train_main, "render", "--run", run, "--split", "all", "--worst", 2, "--out", out,
                            "--root", root, "--width", 256, capsys=capsys)
    assert code == 0, err
    index = json.loads((out / "render.json").read_text())
    assert [s["rank"] for s in index["samples"]] == [0, 1] and index["selection"] == "worst"
    errors = [s["error"] for s in index["samples"]]
    assert index["samples"][0]["metric"] == "ade" and errors == sorted(errors, reverse=True)
    preds = {r["index"]: r for r in _predict_ade(run, tmp_path, capsys)}
    assert errors[0] == pytest.approx(max(r["ade"] for r in preds.values()), rel=1e-5)  # the split's worst
    for s in index["samples"]:
        frames = decode(out / s["mp4"])
        assert len(frames) == s["frames"] == 16 and frames.shape[2] == 256  # 8 observed + 8 future
        with Image_open(out / s["gif"]) as g:
            assert g.n_frames == 16
        uv, inside = expected_pixels(store, s["index"], 256)
        st = Store.open(store)
        dense = np.concatenate([st.read("frames/past", s["index"]), st.read("frames/future", s["index"])])
        assert s["source_frames"] == dense.tolist()
        hits = total = 0
        for t in (0, 7, 8, 15):  # observed and future frames
            for x, y in np.rint(uv[t][inside[t]]).astype(int):
                patch = frames[t, y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).astype(int).mean(0)
                hits += patch[1] > 170 and patch[0] < 110 and patch[2] < 110  # green: the true joint
                total += 1
        assert total > 100 and hits / total > 0.97, (hits, total)
        rng = np.random.default_rng(0)  # control: random pixels of the same frames are rarely that green
        xs, ys = rng.integers(3, 250, 400), rng.integers(3, 90, 400)
        greens = sum(frames[8, y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).astype(int).mean(0)[1] > 170 and
                     frames[8, y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).astype(int).mean(0)[0] < 110 for x, y in zip(xs, ys))
        assert greens / 400 < 0.5


def Image_open(path):
    from PIL import Image

    return Image.open(path)


def _predict_ade(run: Path, tmp: Path, capsys) -> list[dict]:
    import pyarrow.parquet as pq

    path = tmp / "pred.parquet"
    code, _, err = cli(train_main, "predict", "--run", run, "--split", "all", "--out", path, capsys=capsys)
    assert code == 0, err
    t = pq.read_table(path)
    shape = tuple(int(x) for x in t.schema.metadata[b"trajectory_shape"].decode().split(","))
    rows = []
    for r in t.to_pylist():
        pred, true = np.reshape(r["trajectory"], shape), np.reshape(r["target"], shape)
        rows.append({"index": r["index"], "ade": float(np.linalg.norm(pred - true, axis=-1).mean())})
    return rows


def test_render_refuses_what_it_cannot_draw_in_one_line(egodex, tmp_path, capsys):
    root, store, run = egodex
    for args, needle in ((["--samples", "0", "--worst", "2"], "one of --samples"),
                         (["--samples", "x"], "--samples must be"),
                         (["--width", "33"], "--width"),
                         (["--root", tmp_path / "nowhere"], "not found: pass --root"),
                         (["--camera", "fisheye", "--samples", "0"], "--camera must be")):
        code, _, err = cli(train_main, "render", "--run", run, "--out", tmp_path / "r", *args,
                           *([] if "--root" in args else ["--root", root]), capsys=capsys)
        assert code == 2 and needle in err and "Traceback" not in err, (args, err)


def test_eval_and_rollout_write_the_per_frame_curves(egodex, capsys):
    root, store, run = egodex
    code, _, err = cli(train_main, "eval", "--run", run, "--split", "all", capsys=capsys)
    assert code == 0, err
    res = json.loads((run / "eval-all.json").read_text())
    curves = res["curves"]
    assert len(curves["ade_per_frame"]) == 8 and len(curves["latent_fd_per_step"]) == 4  # 8 frames, 4 tubelets
    ade = np.array(curves["ade_per_frame"])
    assert np.mean(ade) == pytest.approx(res["ade"], rel=1e-5)  # every joint valid: the mean of the curve is ADE
    assert (run / "per-frame-all.png").is_file()
    code, _, err = cli(train_main, "rollout", "--run", run, "--split", "all", "--horizons", "4,8", capsys=capsys)
    assert code == 0, err
    ro = json.loads((run / "rollout-all.json").read_text())
    c = ro["curves"]
    assert len(c["latent_fd_per_step"]) == 4 and len(c["ade_per_frame"]) == 8
    assert c["stability"][0] == pytest.approx(1.0) and len(c["stability"]) == len(c["latent_fd_per_block"])
    assert np.mean(c["latent_fd_per_step"][:2]) == pytest.approx(ro["horizons"]["4"]["latent_fd"], rel=1e-5)
    assert (run / "rollout-all.png").is_file()


def test_contact_render_ranks_by_the_probability_error(sim_store, sim_root, tmp_path, capsys):
    run = tmp_path / "run"
    code, _, err = cli(train_main, "fit", "--store", sim_store, "--out", run, "--epochs", 1, "--dim", 32, "--depth", 1,
                       "--heads", 2, "--no-progress", capsys=capsys)
    assert code == 0, err
    out = tmp_path / "render"
    code, _, err = cli(train_main, "render", "--run", run, "--split", "test", "--best", 2, "--out", out, "--root", sim_root,
                       "--width", 128, "--no-gif", capsys=capsys)
    assert code == 0, err
    index = json.loads((out / "render.json").read_text())
    errs = [s["error"] for s in index["samples"]]
    assert index["samples"][0]["metric"] == "|prob - label|" and errs == sorted(errs)
    st = Store.open(sim_store)
    for s in index["samples"]:
        assert not (out / s["mp4"]).with_suffix(".gif").exists()
        frames = decode(out / s["mp4"])
        past, future = st.read("frames/past", s["index"]), st.read("frames/future", s["index"])
        assert len(frames) == s["frames"] == len(past) + len(future)


def test_rollout_render_shows_the_true_and_predicted_latents(tmp_path, capsys, tiny_models):
    base = tmp_path / "bair" / "softmotion30_44k"
    for split, k0 in (("train", 0), ("test", 20)):
        (base / split).mkdir(parents=True)
        (base / split / f"traj_{k0}.tfrecords").write_bytes(tfrecord([bair_trajectory(k0 + k)[0] for k in range(6)]))
    pipe = small_pipeline(tmp_path, "bair", {"max_enc_tokens = 512": "max_enc_tokens = 256"})
    store = tmp_path / "bair.zarr"
    code, log = build(lambda *a: cli(cache_main, *a), pipe, tmp_path / "bair", store)
    assert code == 0, log
    run = tmp_path / "run"
    code, _, err = cli(train_main, "fit", "--store", store, "--out", run, "--epochs", 1, "--dim", 32, "--depth", 1,
                       "--heads", 2, "--eval-split", "test", "--no-progress", capsys=capsys)
    assert code == 0, err
    out = tmp_path / "render"
    code, _, err = cli(train_main, "render", "--run", run, "--samples", "0", "--out", out, "--root", tmp_path / "bair",
                       "--width", 64, capsys=capsys)
    assert code == 0, err
    s = json.loads((out / "render.json").read_text())["samples"][0]
    frames = decode(out / s["mp4"])
    assert len(frames) == 20 and frames.shape[2] == 3 * 64  # 5 observed + 15 rolled out; frame | true | predicted
    observed_pred = frames[0, 20:60, 2 * 64 + 10:3 * 64 - 10].astype(int)
    assert np.abs(observed_pred - 128).max() < 40  # no prediction for an observed step: grey
    st = Store.open(store)
    true = np.concatenate([st.read("vjepa/past", 0), st.read("vjepa/future", 0)])  # [S, P, D]: PCA computed here
    x = true.reshape(-1, true.shape[-1]).astype(np.float64)
    mean = x.mean(0)
    basis = np.linalg.svd(x - mean, full_matrices=False)[2][:3].T
    z = (x - mean) @ basis
    lo, hi = np.percentile(z, 1, axis=0), np.percentile(z, 99, axis=0)
    rgb = (np.clip((z - lo) / (hi - lo), 0, 1) * 255).reshape(len(true), -1, 3)  # [S, P, 3]
    rows = cols = int(round(np.sqrt(true.shape[1])))
    for t in (0, 12):  # frame t shows latent step t (one frame per step)
        for p in range(rows * cols):
            y, x0 = int((p // cols + 0.5) * 64 / rows), 64 + int((p % cols + 0.5) * 64 / cols)
            cell = frames[t, y - 1:y + 2, x0 - 1:x0 + 2].reshape(-1, 3).astype(float).mean(0)
            assert np.abs(cell - rgb[t, p]).max() < 30, (t, p, cell, rgb[t, p])
    assert np.abs(frames[12, 20:60, 2 * 64 + 10:3 * 64 - 10].astype(int) - observed_pred).mean() > 1  # a prediction


def test_inspect_sample_draws_the_audit_with_the_leakage_checks(sim_store, sim_root, tmp_path, capsys):
    out = tmp_path / "audit.png"
    code, stdout, err = cli(cache_main, "inspect", sim_store, "--sample", 3, "--out", out, "--root", sim_root, capsys=capsys)
    assert code == 0, err
    st = Store.open(sim_store)
    b = int(st.read("frames/boundary", 3))
    assert f"every VLM frame < boundary: yes (last VLM frame {int(st.read('frames/vlm', 3).max())})" in stdout
    assert f"every future frame >= boundary: yes (first future frame {int(st.read('frames/future', 3).min())})" in stdout
    assert int(st.read("frames/future", 3).min()) >= b
    from PIL import Image

    with Image.open(out) as im:
        assert im.size[0] > 600 and im.size[1] > 400
    for args, needle in (([sim_store, "--sample", 999, "--out", out, "--root", sim_root], "the store has samples 0-23"),
                         ([sim_store, "--sample", 3], "--sample needs --out"),
                         ([sim_store, "--out", out], "--out goes with --sample")):
        code, _, err = cli(cache_main, "inspect", *args, capsys=capsys)
        assert code == 2 and needle in err, err
