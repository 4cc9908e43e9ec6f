"""`inspect STORE --sample K --out audit.png`: one stored sample's timeline as a picture. The dense
V-JEPA past and future frames and the VLM's frames are marked on the clip's frame axis with the
observation boundary, above thumbnails of each (read back from the source video), the VLM's text,
token counts and a summary of the targets: the picture that shows the VLM saw only the past."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from ..datasets.source_frames import SourceFrames
from ..infra.errors import SampleError, UserError
from ..infra.jsonio import atomic_path
from ..store import Store

PAST, FUTURE, VLM, BOUNDARY = "tab:blue", "tab:orange", "tab:green", "tab:red"


def spread(values: np.ndarray, n: int) -> np.ndarray:
    """At most n of the values, evenly spaced, first and last kept."""
    if len(values) <= n:
        return values
    return values[np.unique(np.linspace(0, len(values) - 1, n).round().astype(int))]


def target_summary(st: Store, i: int) -> list[str]:
    """One line per stored target of sample i: its shape and what it holds in brief."""
    lines = []
    for name in [n for n in st.array_names() if n.startswith("targets/")]:
        v = np.asarray(st.read(name, i))
        if v.size == 1:
            lines.append(f"{name}: {v.reshape(-1)[0]:g}")
        else:
            finite = v[np.isfinite(v)] if v.dtype.kind == "f" else v.reshape(-1)
            stats = (f"min {finite.min():.3g}, mean {finite.mean():.3g}, max {finite.max():.3g}" if finite.size
                     else "no finite value")
            lines.append(f"{name}: {list(v.shape)} ({stats})")
    return lines


def audit_checks(past: np.ndarray, future: np.ndarray, vlm: np.ndarray, boundary: int) -> list[str]:
    """The no-leakage checks of one sample, each line saying what it compares."""
    ok = lambda c: "yes" if c else "NO"  # noqa: E731
    return [f"every V-JEPA past frame < boundary {boundary}: {ok(past.max() < boundary)} (last past frame {past.max()})",
            f"every VLM frame < boundary: {ok(vlm.max() < boundary)} (last VLM frame {vlm.max()})",
            f"every future frame >= boundary: {ok(future.min() >= boundary)} (first future frame {future.min()})"]


def audit_picture(loc, i: int, out: Path, root=None, manifest=None, thumbs: int = 8) -> list[str]:
    """Draw sample i of the store into `out` (PNG); returns the check lines drawn on it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = Store.open(loc)
    if not 0 <= i < st.num_samples:
        raise UserError(f"--sample {i}: the store has samples 0-{st.num_samples - 1}")
    if not st.done_mask()[i]:
        why = st.failures().get(i)
        raise UserError(f"sample {i} is not committed" + (f" (it failed: {why})" if why else " (not built yet)"))
    past, future = (np.asarray(st.read(f"frames/{k}", i), np.int64) for k in ("past", "future"))
    vlm, boundary = np.asarray(st.read("frames/vlm", i), np.int64), int(st.read("frames/boundary", i))
    n_frames = int(st.read("meta/num_frames", i))
    src = SourceFrames(st, root, manifest)
    strips = [("V-JEPA past (observed)", spread(past, thumbs), PAST), ("VLM frames", spread(vlm, thumbs), VLM),
              ("V-JEPA future (targets only)", spread(future, thumbs), FUTURE)]
    try:  # one decode of the clip for all three strips
        pixels = src.read(i, np.concatenate([nums for _, nums, _ in strips]))
    except SampleError as e:
        raise UserError(f"sample {i}: {e}") from None
    images = np.split(pixels, np.cumsum([len(nums) for _, nums, _ in strips])[:-1])
    sid, split = st.strings("sample_id")[i], st.strings("split")[i]
    text = st.strings("text", shards=[i // st.shard_samples])[i]
    checks = audit_checks(past, future, vlm, boundary)
    lens = {s: int(st.read(f"vlm/{s}_len", i)) for s in ("enc", "ar")}

    cols = max(len(nums) for _, nums, _ in strips)
    fig = plt.figure(figsize=(1.6 * cols, 2.2 + 1.7 * len(strips) + 2.2))
    grid = fig.add_gridspec(2 + len(strips), cols, height_ratios=[1.1, *[1.5] * len(strips), 2.0])
    ax = fig.add_subplot(grid[0, :])
    ax.vlines(past, 0.55, 0.95, color=PAST, label=f"V-JEPA past ({len(past)} frames)")
    ax.vlines(future, 0.55, 0.95, color=FUTURE, label=f"V-JEPA future ({len(future)} frames)")
    ax.scatter(vlm, np.full(len(vlm), 0.3), marker="^", color=VLM, label=f"VLM frames ({len(vlm)})", zorder=3)
    ax.axvline(boundary - 0.5, color=BOUNDARY, linestyle="--", label=f"boundary (first unobserved frame {boundary})")
    ax.set_xlim(-0.5, max(n_frames, int(future.max()) + 1) - 0.5), ax.set_ylim(0, 1.25), ax.set_yticks([])
    ax.set_xlabel(f"source frame number (the clip has {n_frames})")
    ax.legend(loc="upper center", ncol=4, fontsize="small", bbox_to_anchor=(0.5, 1.45), frameon=False)
    ax.set_title(f"sample {i}: {sid} ({split})", pad=28)
    for row, ((label, nums, colour), imgs) in enumerate(zip(strips, images), start=1):
        for c in range(cols):
            a = fig.add_subplot(grid[row, c])
            a.set_xticks([]), a.set_yticks([])
            if c < len(nums):
                a.imshow(imgs[c])
                a.set_xlabel(f"frame {nums[c]}", fontsize="small")
                for spine in a.spines.values():
                    spine.set_edgecolor(colour), spine.set_linewidth(3)
            else:
                a.set_axis_off()
            if c == 0:
                a.set_ylabel(label, fontsize="small", color=colour)
    a = fig.add_subplot(grid[-1, :])
    a.set_axis_off()
    body = [*checks, f"VLM tokens: {lens['enc']} prefill, {lens['ar']} generated",
            *textwrap.wrap(f"VLM text: {' '.join(text.split()) or '(none)'}", 160)[:3], *target_summary(st, i)[:6]]
    a.text(0, 1, "\n".join(body), va="top", family="monospace", fontsize=8, transform=a.transAxes)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:  # a reader never sees half a PNG
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return checks
