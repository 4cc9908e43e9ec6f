"""Token semantics shared by the build, the upgrade, the synthetic store and the trainer: the thinking
span, and the per-layer token means a store caches (docs/store.md, "Why the means are cached")."""

from __future__ import annotations

import numpy as np


def thinking_span(enc_ids, enc_n: int, ar_ids, ar_n: int, open_id: int, close_id: int):
    """Per stream, True for tokens inside a thinking span, markers included. The two streams are read as
    one sequence (prompt, then generated tokens): the Thinking chat template opens <think> at the end of
    the prompt, so generation starts inside the span and leaves it at </think>."""
    inside = False
    masks = []
    for ids, n in ((enc_ids, enc_n), (ar_ids, ar_n)):
        m = np.zeros(len(ids), bool)
        for k in range(n):
            if ids[k] == open_id:
                inside = True
            m[k] = inside or ids[k] == close_id
            if ids[k] == close_id:
                inside = False
        masks.append(m)
    return masks[0], masks[1]


def stream_means(enc, ar, enc_len, ar_len, enc_ids, ar_ids, think: list[int]) -> dict[str, np.ndarray]:
    """The cached means of n samples: tokens [n, L, S, Dc] (float32; positions past a sample's length are
    ignored) -> {"vlm/enc_mean", "vlm/ar_mean"} [n, L, Dc], and with both think ids also the `_nospan`
    means (the thinking span left out). A sample with no kept token gets zeros."""
    out = {}
    for s, x, lens in (("enc", enc, enc_len), ("ar", ar, ar_len)):
        valid = np.arange(x.shape[2])[None] < np.asarray(lens)[:, None]  # [n, S]
        masks = {"": valid}
        if len(think) == 2:
            span = np.stack([thinking_span(enc_ids[k], int(enc_len[k]), ar_ids[k], int(ar_len[k]), *think)[s == "ar"]
                             for k in range(len(x))])  # [n, S]
            masks["_nospan"] = valid & ~span
        for suffix, m in masks.items():
            w = m[:, None, :, None].astype(np.float32)  # [n, 1, S, 1]
            out[f"vlm/{s}_mean{suffix}"] = ((x * w).sum(2) / np.maximum(w.sum(2), 1.0)).astype(np.float32)  # [n, L, Dc]
    return out
