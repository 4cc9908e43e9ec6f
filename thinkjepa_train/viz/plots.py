"""PNG plots of a run that know no task: learning curves, guidance, per-frame and rollout curves (matplotlib,
Agg); `pyplot` and `save_figure` for the tasks' own figures (a contact ROC, trajectories)."""

from __future__ import annotations

import json
from pathlib import Path

from thinkjepa_cache.infra.jsonio import atomic_path


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, dpi: int = 100) -> None:
    """Save by rename (a reader never sees half a PNG) and close the figure."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    pyplot().close(fig)


SCORE_KEYS = ("auc", "acc", "balanced_acc")  # in [0, 1], higher is better
DISTANCE_KEYS = ("ade", "fde", "fd", "latent_fd", "latent_sl1", "latent_cd", "loss")  # >= 0, lower is better


def learning_curves(run: Path) -> Path:
    """Training loss per logged step, then the eval metrics per epoch on two panels, scores in [0, 1] and
    distances, so neither squashes the other -> curves.png; guided runs also get guidance.png."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    train = [r for r in rows if r["kind"] == "train"]
    evals = [r for r in rows if r["kind"] == "eval"]
    plt = pyplot()
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(14, 3.5))
    a.plot([r["step"] for r in train], [r["loss"] for r in train], label="loss")
    for part in ("latent", "task"):
        if any(part in r for r in train):
            a.plot([r["step"] for r in train if part in r], [r[part] for r in train if part in r], label=part, alpha=0.7)
    a.set_xlabel("step"), a.set_yscale("log"), a.legend(), a.set_title("training loss")
    split = evals[-1]["split"] if evals else "eval"
    for ax, keys, title in ((b, SCORE_KEYS, "scores"), (c, DISTANCE_KEYS, "distances and loss")):
        shown = [k for k in keys if evals and isinstance(evals[-1].get(k), (int, float))]
        for k in shown:
            ax.plot([r["step"] for r in evals], [r.get(k) for r in evals], marker="o", label=k)
        ax.set_xlabel("step"), ax.set_title(f"{split} {title}")
        if shown:
            ax.legend()
    b.set_ylim(0, 1.02)
    fig.tight_layout()
    path = run / "curves.png"
    save_figure(fig, path)
    if any(r.get("guidance") for r in evals):
        guidance_plot(run, evals)
    return path


def guidance_plot(run: Path, evals: list[dict]) -> Path:
    """Per block over training: the guidance's relative change of the activation, and its size -> guidance.png."""
    evals = [r for r in evals if r.get("guidance")]
    blocks = [g["block"] for g in evals[-1]["guidance"]]
    size_keys = [k for k in ("gamma", "beta", "scale", "shift", "gate") if k in evals[-1]["guidance"][0]]
    plt = pyplot()
    fig, axes = plt.subplots(1, 1 + len(size_keys), figsize=(4.5 * (1 + len(size_keys)), 3.5), squeeze=False)
    steps = [r["step"] for r in evals]
    for ax, key in zip(axes[0], ["ratio", *size_keys]):
        for bi, blk in enumerate(blocks):
            ax.plot(steps, [r["guidance"][bi].get(key) for r in evals], marker=".", label=f"block {blk}")
        ax.set_xlabel("step"), ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_title("||guidance change|| / ||activation||" if key == "ratio" else f"mean |{key}|")
    axes[0, 0].legend(fontsize="small")
    fig.tight_layout()
    path = run / "guidance.png"
    save_figure(fig, path)
    return path


def _curve(ax, ys: list, label: str, xlabel: str) -> None:
    from matplotlib.ticker import MaxNLocator

    xs = [k + 1 for k, y in enumerate(ys) if y is not None]
    ax.plot(xs, [y for y in ys if y is not None], marker=".", label=label)
    ax.set_xlabel(xlabel), ax.legend(fontsize="small")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # steps, frames and blocks count from 1


def per_frame_plot(run: Path, split: str, curves: dict) -> Path | None:
    """eval's curves: latent FD per predicted step and, for trajectories, ADE per future frame
    -> per-frame-<split>.png (None when there is no curve)."""
    shown = {k: v for k, v in curves.items() if v}
    if not shown:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, len(shown), figsize=(4.5 * len(shown), 3.5), squeeze=False)
    for ax, (key, ys) in zip(axes[0], shown.items()):
        per_frame = key.endswith("per_frame")
        _curve(ax, ys, key, "future frame" if per_frame else "predicted latent step")
        ax.set_ylabel("m" if key.startswith("ade") else "L2 per token"), ax.set_title(f"{split}: {key}")
    fig.tight_layout()
    path = run / f"per-frame-{split}.png"
    save_figure(fig, path)
    return path


def rollout_plot(run: Path, split: str, curves: dict, name: str) -> Path:
    """rollout's curves: latent FD per rolled-out step, the stability curve per block and, for
    trajectories, ADE per rolled-out frame -> <name>.png."""
    panels = [("latent_fd_per_step", "rolled-out latent step", "L2 per token"),
              ("stability", "block", "block FD / first block FD"),
              ("ade_per_frame", "rolled-out frame", "m")]
    panels = [p for p in panels if curves.get(p[0])]
    plt = pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.5), squeeze=False)
    for ax, (key, xlabel, ylabel) in zip(axes[0], panels):
        _curve(ax, curves[key], key, xlabel)
        ax.set_ylabel(ylabel), ax.set_title(f"{split} rollout: {key}")
    fig.tight_layout()
    path = run / f"{name}.png"
    save_figure(fig, path)
    return path
