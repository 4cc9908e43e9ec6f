"""Contact: one binary label per sample (Physion's object contact prediction), read out by a head over
the observed and predicted latents; accuracy, balanced accuracy and ROC-AUC (docs/metrics.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..models.heads import ContactHead
from ..viz.drawing import Canvas, error_line, frame_label, wrap
from ..viz.plots import pyplot, save_figure
from .base import Accumulator, Task, Window
from .metrics import contact_metrics, roc_curve


class ContactSums(Accumulator):
    """Probabilities and labels of every sample (the AUC needs them all: one float each)."""

    def add(self, batch: dict, out: dict) -> None:
        self.hold(prob=torch.sigmoid(out["logit"].float()), label=batch["contact"])

    def result(self) -> dict[str, float]:
        a = self.arrays()
        return contact_metrics(a["label"], a["prob"])


class Contact(Task):
    name = "contact"
    help = "a binary label per sample (targets/contact): acc, balanced acc, AUC"
    selection = ("auc", True)
    columns = ("acc", "balanced_acc", "auc")
    metric_names = ("acc", "balanced_acc", "auc")

    def small_arrays(self, cfg) -> list[str]:
        return ["targets/contact"]

    def load(self, store, cfg) -> dict:
        return {"contact": np.asarray(store.read("targets/contact", slice(None)), dtype=np.float32)}

    def item(self, ds, i: int, w: Window) -> dict[str, torch.Tensor]:
        return {"contact": torch.tensor(ds.data.task_data["contact"][i])}

    def needs_predictor(self, cfg) -> bool:
        return cfg.contact_head != "observed"  # observed: the head reads the observed latents only

    def head(self, cfg, layout, predicts: bool):
        steps = layout.past_steps + (layout.future_steps if predicts else 0)
        return ContactHead(layout.dim, steps, layout.patches)

    def vlm_head_shape(self, layout) -> tuple[int, ...]:
        return (1,)

    def vlm_outputs(self, y: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"logit": y[:, 0]}

    def outputs(self, model, batch, past, future_hat):
        seq = past if future_hat is None else torch.cat([past, future_hat], dim=1)  # [B, T, P, D]
        return {"logit": model.head(seq)}

    def loss(self, out, batch, cfg, evaluating):
        return F.binary_cross_entropy_with_logits(out["logit"].float(), batch["contact"].float())

    def metrics(self, keep: bool) -> Accumulator:
        return ContactSums(keep)

    def sample_errors(self, arrays):
        return "|prob - label|", np.abs(arrays["prob"] - arrays["label"])

    def prediction_columns(self, arrays):
        return {"prob": arrays["prob"].tolist(), "label": arrays["label"].astype(int).tolist()}, {}

    def plots(self, run, split, arrays, metrics) -> None:
        if len(set(arrays["label"].tolist())) == 2:  # a ROC curve needs both classes

            fpr, tpr = roc_curve(arrays["label"], arrays["prob"])
            roc_plot(run, split, fpr, tpr, metrics["auc"])

    def render(self, sample, width):
        """Each frame with the label, the predicted probability and the VLM's generated text."""
        p = 1 / (1 + np.exp(-float(sample.out["logit"])))
        label = int(sample.batch["contact"])
        verdict = "right" if (p >= 0.5) == bool(label) else "wrong"
        head = f"label {'contact' if label else 'no contact'}, p(contact) {p:.3f}: {verdict}"
        canvas = Canvas(sample.frames.shape[1:3], width, caption_lines=5)
        text = wrap(f"VLM: {sample.text}", canvas.chars, 2)
        return [canvas.draw([img], [frame_label(sample, t), head, error_line(sample), *text])
                for t, img in enumerate(sample.frames)]


def roc_plot(run: Path, split: str, fpr: np.ndarray, tpr: np.ndarray, auc: float) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4, 4))
    ax.plot(fpr, tpr, label=f"AUC {auc:.3f}")
    ax.plot([0, 1], [0, 1], "--", color="grey")
    ax.set_xlabel("false positive rate"), ax.set_ylabel("true positive rate"), ax.legend(loc="lower right")
    ax.set_title(f"contact ROC ({split})")
    fig.tight_layout()
    path = run / f"roc-{split}.png"
    save_figure(fig, path)
    return path
