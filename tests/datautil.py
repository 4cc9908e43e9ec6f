"""Small datasets in the real on-disk formats for adapter tests: pipelines shrunk for the tiny models,
lossless clips, an EgoDex episode, and a manifest + build through the CLI."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from thinkjepa_cache.datasets.egodex import JOINTS
from thinkjepa_cache.formats.video import write_mp4

REPO = Path(__file__).resolve().parents[1]
SMALL_VLM = {"max_new_tokens = 16": "max_new_tokens = 4", "frame_size = 256": "frame_size = 64",
             "max_enc_tokens = 1536": "max_enc_tokens = 256", 'default_models = "paper"': 'default_models = "tiny"'}


def small_pipeline(tmp: Path, name: str, edits: dict[str, str]) -> Path:
    text = (REPO / "pipelines" / f"{name}.toml").read_text()
    for old, new in {**SMALL_VLM, **edits}.items():
        assert old in text or old in SMALL_VLM, old
        text = text.replace(old, new)
    path = tmp / f"{name}-small.toml"
    path.write_text(text)
    return path


def video(path: Path, n: int, seed: int, size: int | tuple[int, int] = 32) -> np.ndarray:
    h, w = (size, size) if isinstance(size, int) else size
    frames = np.random.default_rng(seed).integers(0, 255, (n, h, w, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_mp4(path, frames, 30, lossless=True)
    return frames


def build(cache_cli, pipeline: Path, root: Path, store: Path) -> tuple[int, str]:
    code, out, err = cache_cli("manifest", "--dataset", pipeline, "--root", root)
    assert code == 0, err
    code, out, err = cache_cli("build", "--dataset", pipeline, "--root", root, "--store", store, "--no-progress",
                               "--decode-workers", "0")
    return code, out + err


def small_egodex_store(tmp: Path, cache_cli, **episode) -> tuple[Path, Path]:
    """Six tasks x two 40-frame episodes built with the small EgoDex pipeline (8 + 8 frames, 4 VLM
    frames) through the CLI: (dataset root, store)."""
    root = tmp / "egodex"
    for k, task in enumerate(["fold", "pour", "stack", "wipe", "cut", "open"]):
        for n in range(2):
            egodex_episode(root, "part1", task, n, 40, 10 * k + n, **episode)
    pipe = small_pipeline(tmp, "egodex", {"past_frames = 32": "past_frames = 8", "future_frames = 32": "future_frames = 8",
                                          "vlm_frames = 32": "vlm_frames = 4"})
    store = tmp / "egodex.zarr"
    code, log = build(cache_cli, pipe, root, store)
    assert code == 0, log
    return root, store


def egodex_episode(root: Path, split: str, task: str, n: int, frames: int, seed: int, *, video_frames=None,
                   drop_key=None, nan=False, size=32, in_view=False) -> np.ndarray:
    """One episode; `in_view`: every joint 1 m in front of the camera, inside its image (intrinsics for `size`)."""
    h, w = (size, size) if isinstance(size, int) else size
    video(root / split / task / f"{n}.mp4", video_frames or frames, seed, (h, w))
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(frames, 52, 3)).astype(np.float32)  # world-frame joint positions
    with h5py.File(root / split / task / f"{n}.hdf5", "w") as f:
        for j, name in enumerate(JOINTS):
            if name == drop_key:
                continue
            m = np.tile(np.eye(4, dtype=np.float32), (frames, 1, 1))
            m[:, :3, 3] = pos[:, j]
            if nan and j == 7:
                m[frames - 1, 0, 3] = np.nan  # the last frame is always sampled
            f[f"transforms/{name}"] = m
            f[f"confidences/{name}"] = rng.random(frames).astype(np.float32)
        cam = np.tile(np.eye(4, dtype=np.float32), (frames, 1, 1))
        a = 0.05 * np.arange(frames)  # camera turns about y and moves: frame t at x = t
        cam[:, 0, 0], cam[:, 0, 2], cam[:, 2, 0], cam[:, 2, 2] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a)
        cam[:, :3, 3] = np.arange(frames)[:, None]
        f["transforms/camera"] = cam
        k = np.array([[700, 0, 960], [0, 700, 540], [0, 0, 1]], np.float32)
        if in_view:  # camera frame (ARKit: y up, looking down -z): x, y within the image at z = -1
            k = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float32)
            local = np.stack([rng.uniform(-0.4, 0.4, (frames, 52)), rng.uniform(-0.4 * h / w, 0.4 * h / w, (frames, 52)),
                              -np.ones((frames, 52))], -1)  # [T, J, 3]
            pos[:] = np.einsum("tij,tkj->tki", cam[:, :3, :3], local) + cam[:, None, :3, 3]
            for j, name in enumerate(JOINTS):
                if name != drop_key:
                    m = np.asarray(f[f"transforms/{name}"])
                    m[:, :3, 3] = pos[:, j]
                    f[f"transforms/{name}"][...] = m
        f["camera/intrinsic"] = k
        f.attrs["task"] = task
        f.attrs["llm_description"] = f"the person does {task}"
    return pos
