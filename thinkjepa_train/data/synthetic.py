"""A small store in the real stage-one format with a planted signal, for the trainer's tests and benchmarks.

The contact label is planted in the VLM states only (a label-dependent direction added to every
token); the V-JEPA latents are label-independent noise. A predictor that uses per-sample guidance can
beat chance; one without guidance, with guidance averaged over the batch, or with the VLM features
permuted across samples cannot. Its arrays come from the store schema (`store_schema`), the one
the build uses, and it is written through thinkjepa_cache.store like a real build, means included.
"""

from __future__ import annotations

import numpy as np

from thinkjepa_cache.store import Store, StoreDims, StoreHeader, TargetSpec, encode, stream_means

THINK_IDS = [7, 8]  # stand-ins for <think>, </think>


def write_synthetic_store(path, n: int = 64, past_steps: int = 2, future_steps: int = 2, grid: int = 2,
                          dim: int = 32, vlm_dim: int = 16, layers=(0, 4, 8), enc_tokens: int = 12, ar_tokens: int = 6,
                          joints: int = 4, action_dim: int = 4, task: str = "contact", seed: int = 0,
                          signal: float = 3.0, permute_vlm: bool = False, shard_samples: int = 8,
                          world_only: bool = False, keep_tokens: bool = True, compress_features: bool = False) -> str:
    """world_only: no camera-frame trajectories, as stores built before they existed; keep_tokens: as the
    build's --tokens/--no-tokens; compress_features: zstd on the bf16 arrays (benchmarks). `path` may be a URL."""
    rng = np.random.default_rng(seed)
    fps = 2  # dense frames per latent step (the tubelet)
    p, L = grid * grid, len(layers)
    tp_f, tf_f = past_steps * fps, future_steps * fps
    joint_dims, n_frames = ("frame", "joint", "xyz"), tp_f + tf_f
    targets = {"contact": TargetSpec((), "int8", ()),
               "trajectory": TargetSpec((n_frames, joints, 3), "float32", joint_dims),
               **({} if world_only else {"trajectory_camera": TargetSpec((n_frames, joints, 3), "float32", joint_dims)}),
               "actions": TargetSpec((n_frames, action_dim), "float32", ("frame", "action_dim"))}
    dims = StoreDims(past_steps, future_steps, p, dim, L, vlm_dim, enc_tokens, ar_tokens, tp_f, tf_f, tp_f,
                     keep_tokens=keep_tokens, targets=targets, compress_features=compress_features)
    header = StoreHeader("synthetic", task, dims, n, min(shard_samples, n), tuple(layers), "Describe this video.",
                         {"vjepa": "synthetic", "vlm": "synthetic"}, {"think": THINK_IDS},
                         {"synthetic": dict(n=n, seed=seed, signal=signal, permute_vlm=permute_vlm)})
    split = np.array(["train"] * n, dtype=object)
    split[int(0.6 * n):int(0.8 * n)] = "val"
    split[int(0.8 * n):] = "test"
    samples = {"sample_id": [f"s{i:04d}" for i in range(n)], "split": split.tolist(), "source": [""] * n,
               "group": [f"g{i % 3}" for i in range(n)], "label": [""] * n}
    store = Store.create(str(path), header, 3, samples=samples)
    label = np.arange(n) % 2
    rng.shuffle(label)
    direction = rng.standard_normal(vlm_dim).astype(np.float32)
    direction /= np.linalg.norm(direction)
    enc = rng.standard_normal((n, L, enc_tokens, vlm_dim)).astype(np.float32)
    ar = rng.standard_normal((n, L, ar_tokens, vlm_dim)).astype(np.float32)
    sign = (2.0 * label - 1.0)[:, None, None, None]
    enc += signal * sign * direction
    ar += signal * sign * direction
    enc_len = rng.integers(enc_tokens // 2, enc_tokens + 1, n)
    ar_len = rng.integers(2, ar_tokens + 1, n)
    enc_ids = rng.integers(10, 100, (n, enc_tokens))
    ar_ids = rng.integers(10, 100, (n, ar_tokens))
    ar_ids[:, 0] = THINK_IDS[1]  # a </think> marker in the thinking stream
    for arr, ln in ((enc, enc_len), (ar, ar_len)):
        pad = np.arange(arr.shape[2])[None, :] >= ln[:, None]  # [n, S]
        arr[np.broadcast_to(pad[:, None, :], arr.shape[:3])] = 0.0  # padding
    enc_ids[np.arange(enc_tokens)[None] >= enc_len[:, None]] = -1
    ar_ids[np.arange(ar_tokens)[None] >= ar_len[:, None]] = -1
    if permute_vlm:
        perm = rng.permutation(n)
        enc, ar, enc_len, ar_len, enc_ids, ar_ids = (x[perm] for x in (enc, ar, enc_len, ar_len, enc_ids, ar_ids))
    actions = rng.standard_normal((n, tp_f + tf_f, action_dim)).astype(np.float32)
    # latents follow a simple action-driven dynamic so rollout has something to learn
    mix = rng.standard_normal((action_dim * fps, dim)).astype(np.float32) / np.sqrt(action_dim * fps)
    steps = past_steps + future_steps
    z = np.zeros((n, steps, p, dim), np.float32)
    z[:, 0] = rng.standard_normal((n, p, dim))
    a_step = actions.reshape(n, steps, -1)
    for t in range(1, steps):
        z[:, t] = 0.9 * z[:, t - 1] + (a_step[:, t] @ mix)[:, None, :]
    traj = np.cumsum(rng.standard_normal((n, tp_f + tf_f, joints, 3)).astype(np.float32) * 0.01, axis=1)
    # each frame's camera frame: a camera that turns about y and moves, so world and camera frames differ
    ang = np.linspace(0.0, 0.6, tp_f + tf_f)[None, :] + rng.uniform(-1, 1, (n, 1))  # [n, T]
    c, s_ = np.cos(ang), np.sin(ang)
    rot = np.zeros((n, tp_f + tf_f, 3, 3), np.float32)
    rot[..., 0, 0], rot[..., 0, 2], rot[..., 1, 1], rot[..., 2, 0], rot[..., 2, 2] = c, s_, 1.0, -s_, c
    shift = np.cumsum(rng.standard_normal((n, tp_f + tf_f, 1, 3)).astype(np.float32) * 0.02, axis=1)
    traj_cam = np.einsum("ntij,ntkj->ntki", rot, traj) + shift
    means = stream_means(enc, ar, enc_len, ar_len, enc_ids, ar_ids, THINK_IDS)  # from the unrounded states
    data = {**means, "vjepa/past": encode(z[:, :past_steps], "bfloat16"), "vjepa/future": encode(z[:, past_steps:], "bfloat16"),
            "vlm/enc": encode(enc, "bfloat16"), "vlm/ar": encode(ar, "bfloat16"),
            "vlm/enc_len": enc_len.astype(np.int32), "vlm/ar_len": ar_len.astype(np.int32),
            "vlm/enc_ids": enc_ids.astype(np.int32), "vlm/ar_ids": ar_ids.astype(np.int32),
            "frames/past": np.tile(np.arange(tp_f, dtype=np.int32), (n, 1)),
            "frames/future": np.tile(np.arange(tp_f, tp_f + tf_f, dtype=np.int32), (n, 1)),
            "frames/vlm": np.tile(np.arange(tp_f, dtype=np.int32), (n, 1)),
            "frames/boundary": np.full(n, tp_f, np.int32), "meta/num_frames": np.full(n, tp_f + tf_f, np.int32),
            "meta/fps": np.full(n, 4.0, np.float32),
            "targets/contact": label.astype(np.int8), "targets/trajectory": traj,
            "targets/trajectory_camera": traj_cam.astype(np.float32), "targets/actions": actions}
    if world_only:
        del data["targets/trajectory_camera"]
    if not keep_tokens:
        del data["vlm/enc"], data["vlm/ar"]
    for sh in range(store.num_shards):
        lo, hi = store.shard_range(sh)
        store.write_shard(sh, {k: v[lo:hi] for k, v in data.items()}, np.ones(hi - lo, bool), np.zeros(hi - lo, bool),
                          [""] * (hi - lo))
    return str(path)
