"""Real dataset adapters on fixture files written in each dataset's own on-disk format.

Each test writes a small dataset (same paths, keys and dtypes as the real one), runs `manifest` and a
`tiny` build, and checks that stored targets equal the fixture's values, and that broken fixtures
become recorded failures with reasons while the other samples stay intact.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import h5py
import numpy as np
import pytest

from thinkjepa_cache.datasets.egodex import JOINTS
from thinkjepa_cache.datasets.egoexo4d import MAP
from thinkjepa_cache.formats.tfrecord import masked_crc, parse_example, read_record, record_offsets
from thinkjepa_cache.infra.errors import SampleError
from thinkjepa_cache.store import Store

from datautil import build, egodex_episode, small_pipeline, video

pytestmark = [pytest.mark.integration, pytest.mark.lowest]  # version-sensitive APIs: CI runs these on the oldest versions too

def assert_failed_with(store: Path, *fragments: str) -> None:
    """Each fragment appears in some recorded failure reason."""
    reasons = list(Store.open(store).failures().values())
    for fragment in fragments:
        assert any(fragment in r for r in reasons), (fragment, reasons)


def committed(store: Path) -> dict[str, int]:
    st = Store.open(store)
    ids = st.strings("sample_id").tolist()
    return {ids[i]: i for i in np.flatnonzero(st.done_mask())}


# ---- EgoDex ---------------------------------------------------------------------------------
def test_egodex_targets_joint_order_world_frame_and_failures(tmp_path, cache_cli):
    root = tmp_path / "egodex"
    poses = {}
    for k, (task, n) in enumerate([("fold", 0), ("fold", 1), ("pour", 0), ("stack", 0)]):
        poses[f"part1/{task}/{n}"] = egodex_episode(root, "part1", task, n, 40, k)
    egodex_episode(root, "part2", "wipe", 0, 40, 10, drop_key="leftThumbTip")  # a missing key
    egodex_episode(root, "part2", "wipe", 1, 40, 11, nan=True)  # a NaN pose in the future window
    egodex_episode(root, "part2", "wipe", 2, 40, 12, video_frames=30)  # video shorter than annotation
    pipe = small_pipeline(tmp_path, "egodex", {"past_frames = 32": "past_frames = 8", "future_frames = 32": "future_frames = 8",
                                               "vlm_frames = 32": "vlm_frames = 4"})
    store = tmp_path / "egodex.zarr"
    code, log = build(cache_cli, pipe, root, store)
    assert code == 3, log  # some failed
    assert_failed_with(store, "missing 'transforms/leftThumbTip'", "non-finite pose of rightRingFingerIntermediateBase",
                       "shorter than its annotation")
    st = Store.open(store)
    done = committed(store)
    assert set(done) == set(poses)
    for sid, i in done.items():
        idx = np.concatenate([st.read("frames/past", i), st.read("frames/future", i)])
        np.testing.assert_array_equal(st.read("targets/trajectory", i), poses[sid][idx])  # paper joint order
        with h5py.File(root / f"{sid}.hdf5", "r") as f:  # each frame's joints in that frame's camera frame
            c2w = f["transforms/camera"][:][idx].astype(np.float64)
        homo = np.concatenate([poses[sid][idx], np.ones((len(idx), 52, 1))], -1)
        expect = np.einsum("tij,tkj->tki", np.linalg.inv(c2w), homo)[..., :3]
        cam_traj = st.read("targets/trajectory_camera", i)
        np.testing.assert_allclose(cam_traj, expect, atol=1e-4)
        assert np.abs(cam_traj - poses[sid][idx]).max() > 1.0  # the two frames differ on this fixture
        cam = st.read("targets/camera_past", i)
        np.testing.assert_array_equal(cam[:, 0, 3], st.read("frames/past", i))  # observed frames' poses only
    assert st.read("targets/trajectory", 0).shape == (16, 52, 3)
    assert JOINTS[0] == "rightLittleFingerMetacarpal" and JOINTS[25] == "rightForearm" and JOINTS[51] == "leftForearm"
    from thinkjepa_cache.datasets.manifest import read_manifest

    rows = read_manifest(root / "manifest.parquet", root)
    by_task = {}
    for r in rows:
        by_task.setdefault(r["group"], set()).add(r["split"])
    assert all(len(s) == 1 for s in by_task.values())  # grouped by task
    assert json.loads(next(r for r in rows if r["group"] == "pour")["extra"])["description"] == "the person does pour"


# ---- EgoExo4D -------------------------------------------------------------------------------
def egoexo_take(root: Path, split: str, uid: str, name: str, annotated: list[int], n_video: int, seed: int,
                few_views_at=None, drop_3d_at=None, with_poses: bool = True) -> dict:
    video(root / "takes" / name / "frame_aligned_videos" / "aria01_214-1.mp4", n_video, seed)
    rng = np.random.default_rng(seed)
    ann, truth = {}, {}
    for fr in annotated:
        joints = {}
        for jn in MAP:
            xyz = rng.normal(size=3).round(4)
            views = 1 if (few_views_at == fr and jn == "left_wrist") else 3
            joints[jn] = {"x": float(xyz[0]), "y": float(xyz[1]), "z": float(xyz[2]), "num_views_for_3d": views}
            truth[(fr, jn)] = xyz
        ann[str(fr)] = [{"annotation3D": joints, "annotation2D": {}}] if drop_3d_at != fr else [{"annotation2D": {}}]
    path = root / "annotations/ego_pose" / split / "hand/annotation" / f"{uid}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(ann))
    if with_poses:  # the Aria camera's world-to-camera [R | t] per frame, turning and moving
        extr = {}
        for fr in annotated:
            a = 0.02 * fr
            r = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            extr[str(fr)] = np.concatenate([r, [[0.1 * fr], [0.0], [1.0]]], 1).round(6).tolist()
            truth[("extrinsic", fr)] = np.asarray(extr[str(fr)])
        poses = {"aria01": {"camera_extrinsics": extr, "camera_intrinsics": np.eye(3).tolist()},
                 "cam01": {"camera_extrinsics": np.eye(4)[:3].tolist()}}
        cp = root / "annotations/ego_pose" / split / "camera_pose" / f"{uid}.json"
        cp.parent.mkdir(parents=True, exist_ok=True)
        cp.write_text(json.dumps(poses))
    return truth


def test_egoexo4d_joint_mapping_masks_and_failures(tmp_path, cache_cli):
    root = tmp_path / "egoexo"
    takes = [("u1", "cooking_1"), ("u2", "cooking_2"), ("u3", "bike_1"), ("u4", "bike_2"), ("u5", "bad_short"),
             ("u6", "no_poses")]
    (root).mkdir()
    (root / "takes.json").write_text(json.dumps([{"take_uid": u, "take_name": n} for u, n in takes]))
    annotated = list(range(0, 60, 3))  # sparse: every third frame
    truth = {u: egoexo_take(root, "train" if k < 3 else "val", u, n, annotated, 60, k, few_views_at=30)
             for k, (u, n) in enumerate(takes[:4])}
    egoexo_take(root, "val", "u5", "bad_short", annotated, 40, 9)  # video shorter than its annotation
    egoexo_take(root, "train", "u6", "no_poses", annotated, 60, 8, with_poses=False)  # no camera_pose file
    pipe = small_pipeline(tmp_path, "egoexo4d", {"past_frames = 32": "past_frames = 8", "future_frames = 32": "future_frames = 8",
                                                 "vlm_frames = 32": "vlm_frames = 4"})
    store = tmp_path / "egoexo.zarr"
    code, log = build(cache_cli, pipe, root, store)
    assert code == 3, log
    assert_failed_with(store, "annotation reaches frame 57", "cannot read camera poses")
    st = Store.open(store)
    done = committed(store)
    assert set(done) == {"u1", "u2", "u3", "u4"}
    inv = {v: k for k, v in MAP.items()}
    for uid, i in done.items():
        traj, valid, numbers = (st.read(f"targets/{k}", i) for k in ("trajectory", "trajectory_valid", "frame_numbers"))
        assert set(numbers.tolist()) <= set(annotated)
        for t, fr in enumerate(numbers.tolist()):
            for j in range(52):
                if j not in inv:
                    assert not valid[t, j]  # metacarpals and forearms: no EgoExo4D joint
                    continue
                np.testing.assert_allclose(traj[t, j], truth[uid][(fr, inv[j])], rtol=1e-6)
                e = truth[uid][("extrinsic", fr)]
                np.testing.assert_allclose(st.read("targets/trajectory_camera", i)[t, j], e[:, :3] @ traj[t, j] + e[:, 3],
                                           atol=1e-5)
                assert valid[t, j] == (not (fr == 30 and inv[j] == "left_wrist"))  # one view: masked
    assert Store.open(store).strings("split")[done["u4"]] == "test"  # val annotations are the test set


# ---- BAIR -----------------------------------------------------------------------------------
def _varint(n: int) -> bytes:
    out = b""
    while True:
        b = n & 0x7F
        n >>= 7
        out += bytes([b | (0x80 if n else 0)])
        if not n:
            return out


def _ld(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def example(features: dict) -> bytes:
    """A tf.train.Example, encoded as TensorFlow does (packed float lists)."""
    entries = b""
    for key, value in features.items():
        if isinstance(value, bytes):
            feat = _ld(1, _ld(1, value))  # BytesList
        else:
            feat = _ld(2, _ld(1, np.asarray(value, "<f4").tobytes()))  # FloatList, packed
        entries += _ld(1, _ld(1, key.encode()) + _ld(2, feat))
    return _ld(1, entries)


def tfrecord(records: list[bytes]) -> bytes:
    out = b""
    for data in records:
        length = struct.pack("<Q", len(data))
        out += length + struct.pack("<I", masked_crc(length)) + data + struct.pack("<I", masked_crc(data))
    return out


def bair_trajectory(seed: int, steps: int = 30, drop=None, imgs: np.ndarray | None = None):
    rng = np.random.default_rng(seed)
    drawn = rng.integers(0, 255, (steps, 64, 64, 3), dtype=np.uint8)
    imgs = drawn if imgs is None else imgs
    act = rng.normal(size=(steps, 4)).astype(np.float32)
    ee = rng.normal(size=(steps, 3)).astype(np.float32)
    feats = {}
    for i in range(steps):
        feats[f"{i}/image_aux1/encoded"] = imgs[i].tobytes()
        feats[f"{i}/image_main/encoded"] = imgs[i, ::-1].tobytes()
        if drop != (i, "action"):
            feats[f"{i}/action"] = act[i]
        feats[f"{i}/endeffector_pos"] = ee[i]
    return example(feats), imgs, act, ee


def test_tfrecord_reader_checks_crc_and_parses_examples(tmp_path):
    data, imgs, act, _ = bair_trajectory(0, steps=3)
    path = tmp_path / "t.tfrecords"
    path.write_bytes(tfrecord([data, data]))
    offs = record_offsets(path)
    assert len(offs) == 2
    ex = parse_example(read_record(path, offs[1]))
    assert ex["1/image_aux1/encoded"][0] == imgs[1].tobytes()
    np.testing.assert_array_equal(ex["2/action"], act[2])
    raw = bytearray(path.read_bytes())
    raw[100] ^= 0xFF  # flip a data byte of record 0
    path.write_bytes(bytes(raw))
    with pytest.raises(SampleError, match="data CRC mismatch"):
        read_record(path, 0)
    path.write_bytes(tfrecord([data])[:-50])
    assert record_offsets(path) == [0]
    with pytest.raises(SampleError, match="truncated"):
        read_record(path, 0)


def test_bair_frames_actions_and_broken_records(tmp_path, cache_cli):
    base = tmp_path / "bair" / "softmotion30_44k"
    (base / "train").mkdir(parents=True)
    (base / "test").mkdir()
    truth = {}
    recs = []
    for k in range(6):
        data, imgs, act, ee = bair_trajectory(k)
        recs.append(data)
        truth[f"train/traj_0_to_255/{k:03d}"] = (imgs, act, ee)
    bad_key, *_ = bair_trajectory(50, drop=(7, "action"))
    recs.append(bad_key)  # record 6: step 7 has no action
    (base / "train" / "traj_0_to_255.tfrecords").write_bytes(tfrecord(recs))
    good, imgs, act, ee = bair_trajectory(60)
    truth["test/traj_256_to_511/000"] = (imgs, act, ee)
    corrupt = bytearray(tfrecord([good]))
    corrupt[5000] ^= 0x01  # record 1 of the test file: crc mismatch
    second = bytes(corrupt)
    third = tfrecord([bair_trajectory(70)[0]])[:-1000]  # record 2: truncated
    (base / "test" / "traj_256_to_511.tfrecords").write_bytes(tfrecord([good]) + second + third)
    pipe = small_pipeline(tmp_path, "bair", {"max_enc_tokens = 512": "max_enc_tokens = 256"})
    store = tmp_path / "bair.zarr"
    code, log = build(cache_cli, pipe, tmp_path / "bair", store)
    assert code == 3, log
    assert_failed_with(store, "'7/action' missing", "data CRC mismatch", "truncated")
    st = Store.open(store)
    done = committed(store)
    assert set(done) == set(truth)
    for sid, i in done.items():
        imgs, act, ee = truth[sid]
        np.testing.assert_array_equal(st.read("frames/past", i), np.arange(5))  # observe x0:x4
        np.testing.assert_array_equal(st.read("frames/future", i), np.arange(5, 20))  # three 5-frame blocks
        np.testing.assert_array_equal(st.read("targets/actions", i), act[:20])
        np.testing.assert_array_equal(st.read("targets/endeffector", i), ee[:20])
        assert st.read("vjepa/past", i).shape[0] == 5  # each frame repeated into one tubelet
    split = st.strings("split").tolist()
    assert split[done["test/traj_256_to_511/000"]] == "test"
    assert all(split[i] in ("train", "val") for s, i in done.items() if s.startswith("train/"))


def test_bair_frames_reach_the_encoder_as_stored(tmp_path):
    """The decoded image_aux1 frames are the raw bytes of the record, each fed twice to V-JEPA."""
    from thinkjepa_cache.datasets import resolve_pipeline
    from thinkjepa_cache.build.decode import prepare_sample

    base = tmp_path / "softmotion30_44k" / "train"
    base.mkdir(parents=True)
    data, imgs, _, _ = bair_trajectory(3)
    (base / "traj_0_to_255.tfrecords").write_bytes(tfrecord([data]))
    pipe = resolve_pipeline("bair")
    row = {"sample_id": "x", "video": "softmotion30_44k/train/traj_0_to_255.tfrecords", "extra": json.dumps({"offset": 0}),
           "label": -1, "annotation": "", "split": "train", "group": ""}
    prep = prepare_sample(0, row, str(tmp_path), pipe)
    np.testing.assert_array_equal(prep.past, np.repeat(imgs[:5], 2, axis=0))
    np.testing.assert_array_equal(prep.vlm, imgs[:5])


def test_bair_rollout_blocks_never_see_later_blocks(tmp_path):
    """Frames after block k change -> the past and blocks <= k are bit-identical (one forward per block);
    encoding the 15 future frames in one forward (future_block_frames = 0) would leak into block 1."""
    import dataclasses

    import torch

    from thinkjepa_cache.build.builder import Models, encode_batch
    from thinkjepa_cache.datasets import resolve_pipeline
    from thinkjepa_cache.build.decode import prepare_sample
    from thinkjepa_cache.encoders.resolve import resolve_models

    _, imgs, _, _ = bair_trajectory(5)
    later = imgs.copy()
    later[10:] = np.random.default_rng(9).integers(0, 255, later[10:].shape, dtype=np.uint8)  # blocks 2-3 change
    base = tmp_path / "softmotion30_44k" / "train"
    base.mkdir(parents=True)
    (base / "traj_0_to_255.tfrecords").write_bytes(tfrecord([bair_trajectory(5)[0], bair_trajectory(5, imgs=later)[0]]))
    pipe = resolve_pipeline("bair")
    assert pipe.vjepa.future_block_frames == 5
    one_pass = dataclasses.replace(pipe, vjepa=dataclasses.replace(pipe.vjepa, future_block_frames=0))
    out = {}
    for name, p in (("blocks", pipe), ("one", one_pass)):
        models = Models(resolve_models(p, "tiny"), p, torch.device("cpu"), torch.float32)
        preps = []
        for k, off in enumerate(record_offsets(base / "traj_0_to_255.tfrecords")):
            row = {"sample_id": str(k), "video": "softmotion30_44k/train/traj_0_to_255.tfrecords",
                   "extra": json.dumps({"offset": off}), "label": -1, "annotation": "", "split": "train", "group": ""}
            preps.append(prepare_sample(k, row, str(tmp_path), p))
        out[name] = encode_batch(models, preps)
    a, b = out["blocks"]
    assert a["future"].shape[0] == 15  # 15 frames, each its own tubelet
    assert torch.equal(a["past"], b["past"])
    assert torch.equal(a["future"][:5], b["future"][:5])  # block 1 (frames 5-9): untouched by frames 10..
    assert not torch.equal(a["future"][5:], b["future"][5:])
    a1, b1 = out["one"]
    assert not torch.equal(a1["future"][:5], b1["future"][:5])  # one forward: block 1 sees the later frames


# ---- Physion readout sets -------------------------------------------------------------------
V15 = {"train": ["pilot_it2_collision_simple_box_0001", "pilot_it2_rollingSliding_simple_collision_box_0002",
                 "pilot_towers_nb4_fr015_SJ000_gr01_mono1_dis0_occ0_tdwroom_0003", "pilot_dominoes_1mid_J025R45_0004",
                 "pilot_linking_nl1-8_mg-1_aNone_bCone_tdwroom_0005", "pilot_containment_bowl_0006",
                 "pilot_it2_drop_simple_box_0007", "pilot_it2_collision_assorted_targets_box_0008"],
       "test": ["pilot_it2_collision_tiny_box_0101", "pilot_it2_rollingSliding_simple_ramp_box_0102",
                "pilot_dominoes_2mid_J020R15_0103"]}


def test_physion_v15_layout_scenarios_labels_and_its_split(tmp_path, cache_cli):
    """Physion v1.5 as physion_evaluator downloads it, written from its description: physion_mp4s/{train,test}/
    <stimulus>.mp4 and all_video_labels.json ({stimulus: {label, contact_frame_label}})."""
    root = tmp_path / "physion15"
    truth = {}
    for split, names in V15.items():
        labels = {}
        for k, name in enumerate(names):
            video(root / "physion_mp4s" / split / f"{name}.mp4", 40, len(truth), size=64)
            labels[name] = {"label": bool(k % 2), "contact_frame_label": 20 + k}
            truth[f"{split}/{name}"] = k % 2
        (root / "physion_mp4s" / split / "all_video_labels.json").write_text(json.dumps(labels))
    pipe = small_pipeline(tmp_path, "physion", {"past_frames = 32": "past_frames = 8", "future_frames = 32": "future_frames = 8",
                                                "vlm_frames = 32": "vlm_frames = 4"})
    store = tmp_path / "physion15.zarr"
    code, log = build(cache_cli, pipe, root, store)
    assert code == 0, log
    from thinkjepa_cache.datasets.manifest import read_manifest

    rows = {r["sample_id"]: r for r in read_manifest(root / "manifest.parquet", root)}
    assert {sid for sid, r in rows.items() if r["split"] == "test"} == {f"test/{n}" for n in V15["test"]}  # kept
    assert {r["split"] for sid, r in rows.items() if sid.startswith("train/")} <= {"train", "val"}
    scen = {sid.split("/")[1]: r["group"] for sid, r in rows.items()}
    assert scen["pilot_it2_collision_simple_box_0001"] == "collision"
    assert scen["pilot_it2_rollingSliding_simple_collision_box_0002"] == "roll"  # "collision" does not count roll names
    assert [scen[n] for n in V15["train"][2:7]] == ["towers", "dominoes", "link", "contain", "drop"]
    assert json.loads(rows["train/pilot_it2_drop_simple_box_0007"]["extra"])["contact_frame_label"] == 26
    st = Store.open(store)
    for sid, i in committed(store).items():
        assert int(st.read("targets/contact", i)) == truth[sid]
    (root / "physion_mp4s" / "test" / "all_video_labels.json").write_text(json.dumps({"other": {"label": True}}))
    code, out, err = cache_cli("manifest", "--dataset", pipe, "--root", root)
    assert code == 2 and "no label for stimulus 'pilot_dominoes_2mid_J020R15_0103'" in err


def test_physion_readout_hdf5_labels_and_a_broken_hdf5(tmp_path, cache_cli):
    root = tmp_path / "physion"
    labels = {}
    for k in range(4):
        trial = f"pilot_it2_collision_{k:04d}"
        video(root / "Collide" / "mp4s-redyellow" / f"{trial}_img.mp4", 40, k, size=64)
        h5 = root / "Collide" / "hdf5" / f"{trial}.hdf5"
        h5.parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(h5, "w") as f:
            for fr in range(40):
                touching = k % 2 == 1 and fr == 30  # contact in one frame only: the OR makes the label
                f[f"frames/{fr:04d}/labels/target_contacting_zone"] = np.array(touching)
        labels[f"Collide/{trial}"] = k % 2
    video(root / "Collide" / "mp4s-redyellow" / "broken_0000_img.mp4", 40, 9, size=64)
    with h5py.File(root / "Collide" / "hdf5" / "broken_0000.hdf5", "w") as f:
        f["frames/0000/labels/other"] = np.array(True)  # no target_contacting_zone
    pipe = small_pipeline(tmp_path, "physion", {"past_frames = 32": "past_frames = 8", "future_frames = 32": "future_frames = 8",
                                                "vlm_frames = 32": "vlm_frames = 4"})
    store = tmp_path / "physion.zarr"
    code, log = build(cache_cli, pipe, root, store)
    assert code == 3, log
    st = Store.open(store)
    assert any("target_contacting_zone" in r or "cannot read Physion label" in r for r in st.failures().values())
    done = committed(store)
    assert set(done) == set(labels)
    for sid, i in done.items():
        assert int(st.read("targets/contact", i)) == labels[sid]


def test_egodex_description_as_optional_prompt_context(tiny_models, pipe):
    """Off by default (the description covers the whole episode, future included); on, it follows the prompt."""
    import dataclasses

    from thinkjepa_cache.build.decode import sample_prompt

    row = {"extra": json.dumps({"description": "fold the towel in half"})}
    assert sample_prompt(row, pipe) is None
    on = dataclasses.replace(pipe, vlm=dataclasses.replace(pipe.vlm, prompt_context="description"))
    text = sample_prompt(row, on)
    assert text == "Describe this video. fold the towel in half"
    assert sample_prompt({"extra": "{}"}, on) is None
    vlm = tiny_models.vlm
    idx = np.arange(8)
    grid = vlm.grid(8)
    base, extra = vlm.prompt_ids(idx, 30.0, grid), vlm.prompt_ids(idx, 30.0, grid, text)
    assert len(extra) > len(base) and "fold the towel in half" in vlm.tok.decode(extra)
