"""The release's cache bundle as a v2 store (docs/release.md): `cache/<task>/<episode>.npz` (V-JEPA
latents of the two 32-frame halves, VLM prefill and generated-token states per layer, token ids, frame
indices), `supervision_hdf5/<task>/<episode>.hdf5` (EgoDex's annotations, joined at the stored
indices) and `manifests/portable_v1/{train_cache.txt, test_cache.txt}` (the release's split).

The release's own correctness checks run first over the whole bundle (one configuration fingerprint,
each file's fingerprint the sha256 of its configuration, frame indices as the release samples them,
the VLM frames before the boundary); a bundle that fails one is a UserError naming the file and the
check, before anything is written. Then shards are written and committed like a build's: a killed
import resumes; a file that cannot be read, or whose supervision is missing, is a recorded failure.
"""

from __future__ import annotations

import hashlib
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..datasets.sampling import SampledClip
from ..infra.errors import SampleError, UserError
from ..infra.lease import store_lease
from ..store import Store, StoreDims, StoreHeader, encode, exists, fingerprint, location, stream_means

MANIFESTS = Path("manifests/portable_v1")
VJEPA_KEYS = ("vjepa_input_feats", "vjepa_target_feats")
INDEX_KEYS = ("past_raw_indices", "target_raw_indices", "qwen_raw_indices", "vjepa_input_frame_indices",
              "vjepa_target_frame_indices")
SMALL_KEYS = (*INDEX_KEYS, "source_total_frames", "split_raw_index", "configuration_json", "cache_config_fingerprint")
UNKNOWN_ID = -2  # a valid prefill token whose id the release does not store (it keeps only generated ids)
EGODEX_FPS = 30.0  # EgoDex's frame rate; the bundle does not record one


@dataclass(frozen=True)
class Bundle:
    root: Path
    files: list[str]  # cache-relative paths, "<task>/<episode>.npz", sorted
    split: dict[str, str]  # per file: train | test (the release's manifests)
    fingerprint: str  # the bundle's one cache_config_fingerprint


V1_NAME = "_L8_nf32_res256_new16_s"  # v1's file names: <task>/<stem>_L8_nf32_res256_new16_sRRofWW.npz


def refuse_v1(root: Path) -> None:
    """v1 caches are not imported: their VLM saw future frames and their V-JEPA features (where a fork's
    script added them) come from one forward over past and future (REFERENCE 4), so the past would
    carry the future; the store's first rule is that it never does."""
    v1 = next((p for p in root.rglob("*.npz") if V1_NAME in p.name), None)
    if v1 is not None:
        raise UserError(f"{v1}: a release v1 cache file: not imported, because v1's VLM saw future frames and its V-JEPA "
                        "features come from one pass over past and future; import the v2 bundle, or rebuild from raw "
                        "EgoDex with `thinkjepa-cache build --dataset egodex`")


def read_lines(path: Path) -> list[str]:
    if not path.is_file():
        refuse_v1(path.parent.parent.parent)
        raise UserError(f"{path.parent.parent.parent}: not a release cache bundle: no {path.relative_to(path.parent.parent.parent)}")
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def scalar(payload, key: str):
    v = np.asarray(payload[key])
    return v.item() if v.ndim == 0 else v


def expected_indices(total: int) -> tuple[np.ndarray, np.ndarray]:
    """The release's sampling: 32 indices over each half of the episode, split at total // 2."""
    mid = total // 2
    return (np.linspace(0, mid - 1, num=32, dtype=np.int64), np.linspace(mid, total - 1, num=32, dtype=np.int64))


def check_small(payload, rel: str) -> str:
    """The release's checks on one file's indices and fingerprint; returns the fingerprint."""
    missing = [k for k in SMALL_KEYS if k not in payload.files]
    if missing:
        raise UserError(f"cache/{rel}: missing {missing}: not a release v2 cache file")
    total = int(scalar(payload, "source_total_frames"))
    past, target = expected_indices(total)
    checks = [("past_raw_indices", past), ("target_raw_indices", target), ("vjepa_input_frame_indices", past),
              ("vjepa_target_frame_indices", target)]
    for key, want in checks:
        if not np.array_equal(np.asarray(payload[key]), want):
            raise UserError(f"cache/{rel}: check failed: {key} is not the release's sampling of {total} frames")
    if int(scalar(payload, "split_raw_index")) != total // 2:
        raise UserError(f"cache/{rel}: check failed: split_raw_index != source_total_frames // 2")
    if np.asarray(payload["qwen_raw_indices"]).max() >= total // 2:
        raise UserError(f"cache/{rel}: check failed: the VLM's frames reach past the observation boundary")
    fp = str(scalar(payload, "cache_config_fingerprint"))
    if hashlib.sha256(str(scalar(payload, "configuration_json")).encode()).hexdigest() != fp:
        raise UserError(f"cache/{rel}: check failed: cache_config_fingerprint is not the sha256 of configuration_json")
    return fp


def read_bundle(root: Path) -> Bundle:
    """The bundle's files and split, after the release's checks on every file's indices and fingerprint."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"{root}: no such folder (expected a release cache bundle)")
    split: dict[str, str] = {}
    for name, s in (("train_cache.txt", "train"), ("test_cache.txt", "test")):
        for rel in read_lines(root / MANIFESTS / name):
            if rel in split:
                raise UserError(f"{root / MANIFESTS}: {rel} is in both train_cache.txt and test_cache.txt")
            split[rel] = s
    fingerprints: dict[str, str] = {}
    for rel in sorted(split):
        path = root / "cache" / rel
        if not path.is_file():
            continue  # a recorded failure of the import, not a bundle check
        try:
            with np.load(path, allow_pickle=False) as payload:
                fingerprints[rel] = check_small(payload, rel)
        except (OSError, ValueError, zipfile.BadZipFile, EOFError):
            continue  # unreadable: recorded as that sample's failure when the import reaches it
    distinct = sorted(set(fingerprints.values()))
    if len(distinct) > 1:
        odd = next(r for r, f in fingerprints.items() if f != fingerprints[next(iter(fingerprints))])
        raise UserError(f"cache/{odd}: check failed: its cache_config_fingerprint differs from the bundle's "
                        f"({len(distinct)} configurations in one bundle)")
    if not distinct:
        raise UserError(f"{root}: no readable cache file among the {len(split)} the manifests name")
    return Bundle(root, sorted(split), split, distinct[0])


def first_payload_dims(bundle: Bundle) -> dict:
    for rel in bundle.files:
        try:
            with np.load(bundle.root / "cache" / rel, allow_pickle=False) as p:
                return {"vjepa": p["vjepa_input_feats"].shape, "vlm": p["vlm_old"].shape}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
            continue
    raise UserError(f"{bundle.root}: no cache file has readable vjepa_input_feats and vlm_old")


def release_pipeline():
    """The EgoDex pipeline at the release's protocol (32 + 32 dense frames, 32 VLM frames): what the
    EgoDex adapter's target specs and supervision join are computed for."""
    from ..datasets import resolve_pipeline  # lazy: brings av

    pipe = resolve_pipeline("egodex")
    return replace(pipe, sampling=replace(pipe.sampling, past_frames=32, future_frames=32, vlm_frames=32))


def header_for(bundle: Bundle, enc_tokens: int, ar_tokens: int, layers: tuple[int, ...], shard_samples: int) -> StoreHeader:
    from ..datasets import get_adapter  # lazy: brings av

    dims = first_payload_dims(bundle)
    steps, patches, dim = dims["vjepa"]
    n_layers, _, vlm_dim = dims["vlm"]
    if len(layers) != n_layers:
        raise UserError(f"--layers {list(layers)}: the bundle's files hold {n_layers} layers")
    targets = get_adapter("egodex").target_specs(release_pipeline())
    sdims = StoreDims(steps, steps, patches, dim, n_layers, vlm_dim, enc_tokens, ar_tokens, 32, 32, 32,
                      logical_dtype="float16", span_means=False, targets=targets)
    build = {"release_bundle": {"fingerprint": bundle.fingerprint, "files": fingerprint(sorted(bundle.split.items())),
                                "enc_tokens": enc_tokens, "ar_tokens": ar_tokens}}
    return StoreHeader("egodex", "trajectory", sdims, len(bundle.files), min(shard_samples, len(bundle.files)), layers,
                       "Describe this video.", {"vjepa": "release cache", "vlm": "release cache"}, {}, build)


def read_sample(bundle: Bundle, rel: str, header: StoreHeader, pipe) -> dict[str, np.ndarray]:
    """One sample's arrays, or a SampleError (recorded). Non-finite features are a bundle error."""
    from ..datasets import get_adapter  # lazy: brings av

    d = header.dims
    path = bundle.root / "cache" / rel
    try:
        with np.load(path, allow_pickle=False) as p:
            payload = {k: p[k] for k in (*VJEPA_KEYS, "vlm_old", "vlm_new", "token_ids", *SMALL_KEYS)}
    except FileNotFoundError:
        raise SampleError(f"cache/{rel}: missing (named in the release's manifests)") from None
    except KeyError as e:
        raise SampleError(f"cache/{rel}: no {e} array") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise SampleError(f"cache/{rel}: unreadable ({type(e).__name__}: {e})") from None
    for key in (*VJEPA_KEYS, "vlm_old", "vlm_new"):
        if not np.isfinite(payload[key]).all():
            raise UserError(f"cache/{rel}: check failed: non-finite values in {key}")
    enc, ar, ids = payload["vlm_old"], payload["vlm_new"], payload["token_ids"].astype(np.int32)
    for key, want in (("vjepa_input_feats", (d.past_steps, d.patches, d.dim)), ("vjepa_target_feats", (d.future_steps, d.patches, d.dim))):
        if payload[key].shape != want:
            raise SampleError(f"cache/{rel}: {key} is {payload[key].shape}, the bundle's other files {want}")
    if enc.shape[0] != d.layers or ar.shape[0] != d.layers or enc.shape[2] != d.vlm_dim or ar.shape[2] != d.vlm_dim:
        raise SampleError(f"cache/{rel}: vlm_old {enc.shape} / vlm_new {ar.shape} do not match [{d.layers}, S, {d.vlm_dim}]")
    if enc.shape[1] > d.enc_tokens or ar.shape[1] > d.ar_tokens:
        raise SampleError(f"cache/{rel}: {enc.shape[1]} prefill / {ar.shape[1]} generated states exceed --enc-tokens "
                          f"{d.enc_tokens} / --ar-tokens {d.ar_tokens} (the release's v2 loader refuses them too)")
    if ar.shape[1] != max(0, len(ids) - 1):
        raise SampleError(f"cache/{rel}: vlm_new has {ar.shape[1]} states for {len(ids)} generated tokens (expected n - 1)")
    total = int(payload["source_total_frames"])
    clip = SampledClip(total // 2, payload["past_raw_indices"], payload["target_raw_indices"], payload["qwen_raw_indices"])
    clip.check()
    sup = Path(rel).with_suffix(".hdf5").as_posix()
    if not (bundle.root / "supervision_hdf5" / sup).is_file():
        raise SampleError(f"supervision_hdf5/{sup}: missing")
    targets = get_adapter("egodex").targets({"annotation": sup, "sample_id": rel}, bundle.root / "supervision_hdf5", clip, pipe)
    enc_pad = np.zeros((d.layers, d.enc_tokens, d.vlm_dim), np.float32)
    enc_pad[:, :enc.shape[1]] = enc
    ar_pad = np.zeros((d.layers, d.ar_tokens, d.vlm_dim), np.float32)
    ar_pad[:, :ar.shape[1]] = ar
    enc_ids = np.full(d.enc_tokens, -1, np.int32)
    enc_ids[:enc.shape[1]] = UNKNOWN_ID
    ar_ids = np.full(d.ar_tokens, -1, np.int32)
    ar_ids[:ar.shape[1]] = ids[:ar.shape[1]]  # the fed-back tokens: all but the last generated one
    return {"vjepa/past": payload["vjepa_input_feats"], "vjepa/future": payload["vjepa_target_feats"],
            "enc": enc_pad, "ar": ar_pad, "vlm/enc_len": np.int32(enc.shape[1]), "vlm/ar_len": np.int32(ar.shape[1]),
            "vlm/enc_ids": enc_ids, "vlm/ar_ids": ar_ids,
            "frames/past": clip.past.astype(np.int32), "frames/future": clip.future.astype(np.int32),
            "frames/vlm": clip.vlm.astype(np.int32), "frames/boundary": np.int32(total // 2),
            "meta/num_frames": np.int32(total), "meta/fps": np.float32(EGODEX_FPS),
            **{f"targets/{k}": v for k, v in targets.items()}}


def shard_arrays(rows: list[dict | None], header: StoreHeader) -> dict[str, np.ndarray]:
    """The shard's rows stacked per array (a failed sample's rows are the arrays' pad values)."""
    specs = {sp.name: sp for sp in header.schema() if sp.name not in ("done", "failed")}
    n = len(rows)
    enc = np.zeros((n, *specs["vlm/enc"].shape), np.float32)
    ar = np.zeros((n, *specs["vlm/ar"].shape), np.float32)
    out: dict[str, np.ndarray] = {}
    for name, sp in specs.items():
        if name in ("vlm/enc", "vlm/ar") or name.endswith("_mean"):
            continue
        out[name] = np.full((n, *sp.shape), sp.pad if sp.pad is not None else 0, dtype=np.float32 if sp.logical_dtype else sp.dtype)
    for i, r in enumerate(rows):
        if r is None:
            continue
        enc[i], ar[i] = r["enc"], r["ar"]
        for name in out:
            out[name][i] = r[name]
    means = stream_means(enc, ar, out["vlm/enc_len"], out["vlm/ar_len"], out["vlm/enc_ids"], out["vlm/ar_ids"], [])
    feats = {k: encode(v, header.dims.logical_dtype) for k, v in out.items() if specs[k].logical_dtype}
    return {**out, **feats, **means, "vlm/enc": encode(enc, header.dims.logical_dtype),
            "vlm/ar": encode(ar, header.dims.logical_dtype)}


def import_release_cache(root: Path, store_loc: str, enc_tokens: int = 1280, ar_tokens: int = 16,
                         layers: tuple[int, ...] = (0, 4, 8, 12, 16, 20, 24, 27), shard_samples: int = 8,
                         clevel: int = 3, progress=lambda n=1: None) -> tuple[int, int, dict[int, str]]:
    """Import (or resume importing) a bundle; returns (committed now, already done, failures)."""
    bundle = read_bundle(Path(root))
    loc = location(store_loc)
    with store_lease(loc) as lease:
        header = header_for(bundle, enc_tokens, ar_tokens, tuple(layers), shard_samples)
        if exists(loc) and not Store.is_creating(loc):
            store = Store.open(loc, mode="r+")
            if store.header.build != header.build:
                raise UserError(f"{loc}: holds another import (or a build); choose another --store or delete it")
        else:
            ids = [r[:-4] for r in bundle.files]
            store = Store.create(loc, header, clevel, samples={"sample_id": ids, "split": [bundle.split[r] for r in bundle.files],
                                                               "source": [f"cache/{r}" for r in bundle.files]})
        pipe = release_pipeline()
        committed = skipped = 0  # samples
        for sh in range(store.num_shards):
            lo, hi = store.shard_range(sh)
            shard_done, shard_failed = store.shard_markers(sh)
            if (shard_done | shard_failed).all():  # committed: every sample done or recorded failed
                skipped += int(shard_done.sum())
                progress(hi - lo)
                continue
            rows, reasons = [], []
            for rel in bundle.files[lo:hi]:
                try:
                    rows.append(read_sample(bundle, rel, store.header, pipe))
                    reasons.append("")
                except SampleError as e:
                    rows.append(None)
                    reasons.append(str(e))
                progress()
            ok = np.array([r is not None for r in rows])
            lease.check()
            store.write_shard(sh, shard_arrays(rows, store.header), ok, ~ok, reasons)
            committed += int(ok.sum())
        return committed, skipped, store.failures()
