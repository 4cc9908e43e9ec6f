"""Release compatibility on real stores: the release profiles train, release checkpoints import from
fixtures written from the documented keys and shapes, the released cache imports (REFERENCE 4b; no
release code is used here; each option by hand is in test_release_options.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from thinkjepa_train.cli import main as train_main
from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.data.synthetic import write_synthetic_store
from thinkjepa_train.world.model import WorldModel

from conftest import run_main
from datautil import egodex_episode, small_egodex_store, small_pipeline
from trainutil import batch_for, release_checkpoint

pytestmark = pytest.mark.integration


def train_cli(capsys, *args):
    return run_main(train_main, [str(a) for a in args], capsys)


def profile(name: str, **kw) -> TrainConfig:
    return TrainConfig(**{**TrainConfig.from_file(name), **kw}).validate()


def test_profiles_set_every_field_they_name_and_flags_override(tmp_path, capsys):
    for name in ("release-v1", "release-v2"):
        values = TrainConfig.from_file(name)
        assert values["rope"] == "vjepa2" and values["adapters"] == "separate" and values["head"] == "release"
    assert TrainConfig.from_file("release-v1")["guidance_batch_mean"] is True
    assert TrainConfig.from_file("release-v2")["attention"] == "causal"
    code, _, err = train_cli(capsys, "fit", "--config", "release-v9", "--store", tmp_path / "x.zarr")
    assert code == 2 and "not a shipped profile (release-v1, release-v2)" in err


# ---- the profiles on real stores ------------------------------------------------------------
class _Quiet:
    """capsys for a module-scoped fixture's CLI calls: output stays on the console."""

    def readouterr(self):
        return type("Captured", (), {"out": "", "err": ""})()


@pytest.fixture(scope="module")
def egodex_store(tmp_path_factory, tiny_models):
    from thinkjepa_cache.cli import main as cache_main

    def cache_cli(*args):
        return run_main(cache_main, [str(a) for a in args], _Quiet())

    return small_egodex_store(tmp_path_factory.mktemp("egodex"), cache_cli)[1]


@pytest.mark.parametrize("name", ["release-v1", "release-v2"])
def test_release_profiles_train_and_evaluate_on_egodex(egodex_store, tmp_path, capsys, name):
    run = tmp_path / name
    code, out, err = train_cli(capsys, "fit", "--config", name, "--store", egodex_store, "--out", run, "--epochs", 2,
                               "--batch-size", 4, "--dim", 32, "--depth", 2, "--heads", 2,
                               "--no-progress")
    assert code == 0, err
    cfg = json.loads((run / "config.json").read_text())["config"]
    assert cfg["rope"] == "vjepa2" and cfg["epochs"] == 2 and cfg["dim"] == 32  # the profile, flags over it
    code, out, err = train_cli(capsys, "eval", "--run", run, "--split", "test")
    assert code == 0, err
    res = json.loads((run / "eval-test.json").read_text())
    assert np.isfinite(res["ade"]) and np.isfinite(res["latent_fd"])


def test_rollout_from_the_clip_start(tmp_path, capsys):
    store = write_synthetic_store(tmp_path / "t.zarr", task="trajectory", past_steps=2, future_steps=2, n=16)
    run = tmp_path / "run"
    code, _, err = train_cli(capsys, "fit", "--store", store, "--out", run, "--epochs", 1, "--dim", 32, "--depth", 2,
                             "--heads", 2, "--past-steps", 1, "--future-steps", 1, "--no-progress")
    assert code == 0, err
    code, out, err = train_cli(capsys, "rollout", "--run", run, "--start", "clip", "--horizons", "2,4,6,8")
    assert code == 0, err
    res = json.loads((run / "rollout-test-clip.json").read_text())
    # from the clip's first step, 3 steps (6 frames) follow it; 8 frames do not fit
    assert res["start"] == "clip" and "A" in res["horizons"]["6"] and "skipped" in res["horizons"]["8"]
    code, out, err = train_cli(capsys, "rollout", "--run", run, "--horizons", "2,4,6")
    res = json.loads((run / "rollout-test.json").read_text())
    assert "A" in res["horizons"]["4"] and "skipped" in res["horizons"]["6"]  # from the boundary: 2 steps follow


# ---- release checkpoints --------------------------------------------------------------------
class PickledCode:
    """An object only pickled code can rebuild: a checkpoint holding one is refused."""


@pytest.fixture(scope="module")
def traj_store(tmp_path_factory):
    return write_synthetic_store(tmp_path_factory.mktemp("rel") / "traj.zarr", task="trajectory", n=24)


def test_import_release_checkpoint_loads_every_parameter_and_evaluates(traj_store, tmp_path, capsys):
    assert len(release_checkpoint(384, 1024, 2048, 12, 52, 512)["predictor"]) == 227  # the documented key count
    doc = release_checkpoint(32, 32, 16, 2, 4, 16)
    src = tmp_path / "ckpt_best.pt"
    torch.save(doc, src)
    run = tmp_path / "imported"
    code, out, err = train_cli(capsys, "import-release", src, "--out", run, "--store", traj_store,
                               "--profile", "release-v2", "--heads", 2)
    assert code == 0, err
    from trainutil import opened

    model, data, cfg = opened(run, None)
    assert (cfg.dim, cfg.depth, cfg.cond_hidden) == (32, 2, 16)
    fresh = WorldModel(cfg, data.layout, data.task)
    for name, p in model.named_parameters():  # every parameter loaded: none keeps its initial value
        assert not torch.equal(p, dict(fresh.named_parameters())[name]), name
    torch.testing.assert_close(model.predictor.blocks[1].mlp[3].weight, doc["predictor"]["rollout_layers.1.mlp.fc2.weight"])
    torch.testing.assert_close(model.conditioner.gates, doc["predictor"]["guidance_layer_scale"].reshape(2, 1))
    torch.testing.assert_close(model.head.fc_out.weight, doc["cls_model"]["fc_out.weight"])
    # its forward on a fixed input: the release weights loaded in memory, and after the run folder's round trip
    direct = WorldModel(cfg, data.layout, data.task).eval()
    from thinkjepa_train.release.checkpoint import mapped_state

    state, _ = mapped_state(doc)
    direct.load_state_dict(state)
    batch = batch_for(data.layout, b=2)
    with torch.no_grad():
        a, b = direct(batch), model(batch)
    torch.testing.assert_close(a["traj"], b["traj"], rtol=0, atol=0)
    rec = json.loads((run / "release-import.json").read_text())
    assert rec["args"]["epochs"] == 200 and len(rec["sha256"]) == 64
    for cmd in (["eval", "--run", run, "--split", "test"], ["rollout", "--run", run, "--horizons", "2,4"],
                ["predict", "--run", run, "--split", "test", "--out", tmp_path / "p.parquet"],
                ["tabulate", run]):
        code, out, err = train_cli(capsys, *cmd)
        assert code == 0, (cmd, err)


def test_import_release_takes_its_options_from_the_checkpoints_args(traj_store, tmp_path, capsys):
    """The args' layer selector, head input and windows set the run; --print-config shows it and writes
    nothing; --set overrides; a value we do not reproduce is one line."""
    doc = release_checkpoint(32, 32, 16, 2, 4, 16)
    doc["args"].update(thinkjepa_vlm_layer_selector="index", thinkjepa_vlm_layer_index=1, joint_pred=True)
    src = tmp_path / "ckpt.pt"
    torch.save(doc, src)
    base = ["import-release", src, "--store", traj_store, "--profile", "release-v1", "--heads", 2]
    code, out, err = train_cli(capsys, *base, "--print-config")
    assert code == 0, err
    cfg = json.loads(out)
    assert (cfg["layers"], cfg["head_input"], cfg["future_steps"], cfg["epochs"]) == ("4", "all", 2, 200)
    assert list(tmp_path.iterdir()) == [src]  # nothing written
    code, out, err = train_cli(capsys, *base, "--print-config", "--set", "layers=all", "--set", "epochs=3")
    assert code == 0 and (json.loads(out)["layers"], json.loads(out)["epochs"]) == ("all", 3), err
    code, _, err = train_cli(capsys, *base, "--out", tmp_path / "run")
    assert code == 0, err
    from trainutil import opened

    model, data, c = opened(tmp_path / "run", None)
    assert data.layout.vlm_layers == (4,) and c.head_input == "all"
    code, _, err = train_cli(capsys, *base, "--print-config", "--set", "no_such=1")
    assert code == 2 and "no_such" in err, err
    doc["args"]["trajmode"] = "track"
    torch.save(doc, src)
    code, _, err = train_cli(capsys, *base, "--out", tmp_path / "run2")
    assert code == 2 and "args.trajmode = 'track'" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run2").exists()


def test_import_release_maps_the_old_names_too(traj_store, tmp_path, capsys):
    src = tmp_path / "old.pt"
    torch.save(release_checkpoint(32, 32, 16, 2, 4, 16, legacy=True), src)
    code, _, err = train_cli(capsys, "import-release", src, "--out", tmp_path / "r", "--store", traj_store,
                             "--profile", "release-v1", "--heads", 2)
    assert code == 0, err


def test_bad_release_checkpoints_are_one_line_and_write_nothing(traj_store, tmp_path, capsys):
    doc = release_checkpoint(32, 32, 16, 2, 4, 16)
    del doc["predictor"]["rollout_layers.1.attn.qkv.bias"]
    doc["cls_model"]["extra.weight"] = torch.zeros(2)
    cases = {"missing.pt": (doc, "missing ['predictor.blocks.1.attn.qkv.bias']")}
    shaped = release_checkpoint(32, 32, 16, 2, 4, 16)
    shaped["cls_model"]["fc_out.weight"] = torch.zeros(9, 32)
    cases["shaped.pt"] = (shaped, "mis-shaped ['head.fc_out.weight (9, 32) != (12, 32)']")
    for name, (d, msg) in cases.items():
        torch.save(d, tmp_path / name)
        run = tmp_path / f"run-{name}"
        code, _, err = train_cli(capsys, "import-release", tmp_path / name, "--out", run, "--store", traj_store,
                                 "--profile", "release-v2", "--heads", 2)
        assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err
        assert "unexpected ['head.extra.weight']" in err or name != "missing.pt"
        assert not run.exists()

    torch.save({"predictor": {}, "cls_model": {}, "obj": PickledCode()}, tmp_path / "code.pt")
    code, _, err = train_cli(capsys, "import-release", tmp_path / "code.pt", "--out", tmp_path / "c", "--store",
                             traj_store, "--profile", "release-v2")
    assert code == 2 and "needs pickled code" in err and len(err.strip().splitlines()) == 1
    code, _, err = train_cli(capsys, "import-release", tmp_path / "code.pt", "--out", tmp_path / "c", "--store",
                             traj_store, "--profile", "v3")
    assert code == 2 and "--profile must be release-v1 or release-v2" in err
    assert not (tmp_path / "c").exists()


# ---- the released cache ---------------------------------------------------------------------
def release_bundle(root: Path, episodes: dict[str, list[int]], test: set[str], frames: int = 80, layers: int = 8,
                   vlm_dim: int = 8, dim: int = 8, patches: int = 4, seed: int = 0) -> dict[str, dict]:
    """A release v2 cache bundle in its documented layout and keys (REFERENCE 4b), small sizes."""
    import hashlib

    rng = np.random.default_rng(seed)
    config = json.dumps({"schema": "thinkjepa.causal_split.v2", "layers": [0, 4, 8, 12, 16, 20, 24, 27]})
    fp = hashlib.sha256(config.encode()).hexdigest()
    written, train_lines, test_lines = {}, [], []
    for task, eps in episodes.items():
        for k, ep in enumerate(eps):
            rel = f"{task}/{ep}.npz"
            egodex_episode(root / "supervision_hdf5", "", task, ep, frames, seed + 10 * k + len(task))
            (root / "supervision_hdf5" / task / f"{ep}.mp4").unlink()  # the bundle ships annotations only
            mid = frames // 2
            past = np.linspace(0, mid - 1, 32, dtype=np.int64)
            target = np.linspace(mid, frames - 1, 32, dtype=np.int64)
            s_in, n_gen = int(rng.integers(6, 12)), int(rng.integers(2, 6))
            payload = {"imgs": np.zeros((64, 4, 4, 3), np.uint8),
                       "vjepa_input_feats": rng.normal(size=(16, patches, dim)).astype(np.float16),
                       "vjepa_target_feats": rng.normal(size=(16, patches, dim)).astype(np.float16),
                       "vlm_old": rng.normal(size=(layers, s_in, vlm_dim)).astype(np.float16),
                       "vlm_new": rng.normal(size=(layers, n_gen - 1, vlm_dim)).astype(np.float16),
                       "token_ids": rng.integers(100, 200, n_gen).astype(np.int32), "input_valid_len": np.int64(s_in),
                       "past_raw_indices": past, "target_raw_indices": target, "qwen_raw_indices": past,
                       "vjepa_input_frame_indices": past, "vjepa_target_frame_indices": target,
                       "vlm_observation_frame_indices": past, "source_total_frames": np.int64(frames),
                       "split_raw_index": np.int64(mid), "vjepa_tubelet_size": np.int64(2),
                       "configuration_json": np.array(config), "cache_config_fingerprint": np.array(fp)}
            (root / "cache" / task).mkdir(parents=True, exist_ok=True)
            np.savez_compressed(root / "cache" / rel, **payload)
            written[rel] = payload
            (test_lines if rel in test else train_lines).append(rel)
    (root / MANIFEST_DIR).mkdir(parents=True, exist_ok=True)
    (root / MANIFEST_DIR / "train_cache.txt").write_text("\n".join(train_lines) + "\n")
    (root / MANIFEST_DIR / "test_cache.txt").write_text("\n".join(test_lines) + "\n")
    (root / MANIFEST_DIR / "meta.json").write_text(json.dumps({"dataset": "egodex", "train_count": len(train_lines)}))
    return written


MANIFEST_DIR = Path("manifests/portable_v1")
EPISODES = {"fold": [0, 1, 2], "pour": [0, 1], "stack": [0, 1, 2], "wipe": [0, 1]}


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    from thinkjepa_cache.release.cache import import_release_cache

    tmp = tmp_path_factory.mktemp("bundle")
    files = release_bundle(tmp / "bundle", EPISODES, test={"pour/0.npz", "wipe/1.npz"})
    store = tmp / "imported.zarr"
    committed, skipped, failed = import_release_cache(tmp / "bundle", str(store), enc_tokens=16, ar_tokens=8, shard_samples=4)
    assert (committed, skipped, failed) == (10, 0, {})
    return tmp / "bundle", store, files


def test_imported_cache_holds_the_bundle_and_verifies(imported, capsys):
    from thinkjepa_cache.cli import main as cache_main
    from thinkjepa_cache.store import Store

    bundle, store, files = imported
    st = Store.open(store)
    ids = st.strings("sample_id").tolist()
    assert ids == sorted(r[:-4] for r in files)
    assert {i: s for i, s in zip(ids, st.strings("split").tolist()) if s == "test"} == {"pour/0": "test", "wipe/1": "test"}
    for i, sid in enumerate(ids):
        p = files[f"{sid}.npz"]
        np.testing.assert_array_equal(st.read("vjepa/past", i), p["vjepa_input_feats"])
        np.testing.assert_array_equal(st.read("vjepa/future", i), p["vjepa_target_feats"])
        s_in, a = p["vlm_old"].shape[1], p["vlm_new"].shape[1]
        assert int(st.read("vlm/enc_len", i)) == s_in and int(st.read("vlm/ar_len", i)) == a
        np.testing.assert_array_equal(st.read("vlm/ar_ids", i)[:a], p["token_ids"][:a])
        np.testing.assert_array_equal(st.read("frames/future", i), p["target_raw_indices"])
        np.testing.assert_allclose(st.read("vlm/enc_mean", i), p["vlm_old"].astype(np.float32).mean(1), rtol=1e-5, atol=1e-6)
        import h5py

        with h5py.File(bundle / "supervision_hdf5" / f"{sid}.hdf5") as f:  # the supervision at the stored indices
            idx = np.concatenate([p["past_raw_indices"], p["target_raw_indices"]])
            np.testing.assert_allclose(st.read("targets/trajectory", i)[:, 0], f["transforms/rightLittleFingerMetacarpal"][:][idx, :3, 3])
    code, out, err = run_main(cache_main, ["verify", str(store)], capsys)
    assert code == 0, out + err


def test_imported_cache_resumes_and_records_failures(tmp_path, capsys):
    from thinkjepa_cache.cli import main as cache_main
    from thinkjepa_cache.store import Store

    files = release_bundle(tmp_path / "b", {"fold": [0, 1, 2, 3]}, test={"fold/3.npz"})
    (tmp_path / "b" / "supervision_hdf5" / "fold" / "2.hdf5").unlink()  # a missing annotation: that sample fails
    store = tmp_path / "s.zarr"
    args = ["import-release", str(tmp_path / "b"), "--store", str(store), "--enc-tokens", 16, "--ar-tokens", 8,
            "--shard-samples", 2, "--no-progress"]
    code, out, err = run_main(cache_main, [str(a) for a in args], capsys)
    assert code == 3 and "supervision_hdf5/fold/2.hdf5: missing" in out + err
    assert Store.open(store).failures() == {2: "supervision_hdf5/fold/2.hdf5: missing"}
    code, out, err = run_main(cache_main, [str(a) for a in args], capsys)  # a rerun: everything already resolved
    assert "0 samples imported, 3 already done" in out and len(files) == 4


def test_bad_bundles_are_one_line_naming_the_file_and_check(tmp_path, capsys):
    from thinkjepa_cache.cli import main as cache_main

    def run(bundle):
        return run_main(cache_main, ["import-release", str(bundle), "--store", str(tmp_path / f"{bundle.name}.zarr"),
                                     "--enc-tokens", "16", "--ar-tokens", "8", "--no-progress"], capsys)

    cases = {}
    b = tmp_path / "indices"
    release_bundle(b, {"fold": [0, 1]}, test=set())
    p = dict(np.load(b / "cache/fold/1.npz"))
    p["target_raw_indices"] = p["target_raw_indices"][::-1].copy()
    np.savez(b / "cache/fold/1.npz", **p)
    cases[b] = "cache/fold/1.npz: check failed: target_raw_indices is not the release's sampling"
    b = tmp_path / "fingerprint"
    release_bundle(b, {"fold": [0, 1]}, test=set())
    p = dict(np.load(b / "cache/fold/1.npz"))
    p["configuration_json"] = np.array('{"other": 1}')
    import hashlib

    p["cache_config_fingerprint"] = np.array(hashlib.sha256(b'{"other": 1}').hexdigest())
    np.savez(b / "cache/fold/1.npz", **p)
    cases[b] = "cache/fold/1.npz: check failed: its cache_config_fingerprint differs from the bundle's"
    b = tmp_path / "nonfinite"
    release_bundle(b, {"fold": [0, 1]}, test=set())
    p = dict(np.load(b / "cache/fold/0.npz"))
    p["vjepa_target_feats"][3, 1, 2] = np.nan
    np.savez(b / "cache/fold/0.npz", **p)
    cases[b] = "cache/fold/0.npz: check failed: non-finite values in vjepa_target_feats"
    b = tmp_path / "leak"
    release_bundle(b, {"fold": [0]}, test=set())
    p = dict(np.load(b / "cache/fold/0.npz"))
    p["qwen_raw_indices"] = p["target_raw_indices"]
    np.savez(b / "cache/fold/0.npz", **p)
    cases[b] = "check failed: the VLM's frames reach past the observation boundary"
    (tmp_path / "empty").mkdir()
    cases[tmp_path / "empty"] = "not a release cache bundle: no manifests/portable_v1/train_cache.txt"
    v1 = tmp_path / "v1" / "fold"
    v1.mkdir(parents=True)
    np.savez(v1 / "0_L8_nf32_res256_new16_s00of01.npz", vlm_old=np.zeros((8, 1, 4, 8), np.float16),
             vjepa_feats=np.zeros((64, 128, 8), np.float16))
    cases[tmp_path / "v1"] = "a release v1 cache file: not imported, because v1's VLM saw future frames"
    for bundle, msg in cases.items():
        code, out, err = run(bundle)
        assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, (bundle.name, err)


@pytest.mark.parametrize("name", ["release-v1", "release-v2"])
def test_release_profiles_train_on_an_imported_cache(imported, tmp_path, capsys, name):
    from thinkjepa_train.data.samples import StoreData

    bundle, store, files = imported
    run = tmp_path / name
    flags = ["--enc-tokens", 5] if name == "release-v1" else []  # v1 keeps the first 480 prefill tokens: here 5
    code, out, err = train_cli(capsys, "fit", "--config", name, "--store", store, "--out", run, "--epochs", 2,
                               "--batch-size", 4, "--dim", 32, "--depth", 2, "--heads", 2, "--no-progress", *flags)
    assert code == 0, err
    code, out, err = train_cli(capsys, "eval", "--run", run, "--split", "test")
    assert code == 0, err
    # per sample, what the release's loader hands its trainer: v1 the first 480 (here 5) prefill states,
    # v2 every one (padding masked), and the generated-token states
    cfg = TrainConfig(**{**TrainConfig.from_file(name), "store": str(store), **({"enc_tokens": 5} if flags else {})})
    data = StoreData(cfg)
    ds = data.dataset("train")
    item = ds[0]
    p = files[f"{data.sample_id[int(ds.indices[0])]}.npz"]
    keep = 5 if flags else p["vlm_old"].shape[1]
    np.testing.assert_allclose(item["enc_mean"], p["vlm_old"][:, :keep].astype(np.float32).mean(1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(item["ar_mean"], p["vlm_new"].astype(np.float32).mean(1), rtol=1e-5, atol=1e-5)


def test_manifest_with_a_release_split_method(tmp_path, capsys):
    from thinkjepa_cache.cli import main as cache_main
    from thinkjepa_cache.datasets.manifest import read_manifest

    root = tmp_path / "egodex"
    for k, task in enumerate(["fold", "pour", "stack"]):
        for n in range(3):
            egodex_episode(root, "part1", task, n, 12, 3 * k + n)
    pipe = small_pipeline(tmp_path, "egodex", {"[split]": '[split]\nmethod = "release-v1"', "seed = 0": "seed = 42",
                                               "train = 0.81": "train = 0.9", "val = 0.09": "val = 0.0"})
    code, out, err = run_main(cache_main, ["manifest", "--dataset", str(pipe), "--root", str(root)], capsys)
    assert code == 0, err
    rows = read_manifest(root / "manifest.parquet", root)
    assert sorted(r["split"] for r in rows) == ["test"] + ["train"] * 8  # int(9 * 0.9) = 8, no val
    bad = small_pipeline(tmp_path, "egodex", {"[split]": '[split]\nmethod = "release-v3"'})
    code, out, err = run_main(cache_main, ["manifest", "--dataset", str(bad), "--root", str(root)], capsys)
    assert code == 2 and "'split.method' must be release-v1 or release-v2" in err
