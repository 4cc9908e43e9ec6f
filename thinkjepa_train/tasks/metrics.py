"""The paper's metrics, exactly as docs/metrics.md defines them (REFERENCE section 2). numpy in, floats out."""

from __future__ import annotations

import numpy as np

ACC_THRESHOLD_M = 0.05  # a joint is "accurate" when its L2 error is under 5 cm


def trajectory_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    """ADE, FDE, Acc of trajectories [B, T, J, 3] in metres; `valid` [B, T, J] masks joints a dataset lacks.

    err = ||pred - gt||_2 over xyz. ADE: mean over (T, J) per sample, then over samples. FDE: mean over J
    at the last frame per sample, then over samples. Acc: fraction of (sample, frame, joint) with err < 5 cm.
    With a mask, each mean runs over the valid entries; samples with none valid are left out.
    """
    sums = TrajectorySums()
    sums.add(pred, gt, valid)
    return sums.result()


def latent_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """FD, SL1, CD of predicted vs target latents [..., D], computed in float32.

    FD: L2 distance along D, averaged over tokens. SL1: smooth L1 (beta 1), mean over elements.
    CD: 1 - cosine similarity along D, averaged over tokens.
    """
    sums = LatentSums()
    sums.add(pred, target)
    return sums.result()


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve = P(score of a positive > score of a negative), ties counted half."""
    y, s = np.asarray(labels).astype(bool), np.asarray(scores, np.float64)
    pos, neg = s[y], s[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")  # undefined with one class only
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    i = 0
    while i < len(s):  # average ranks over ties (1-based)
        j = i
        while j + 1 < len(s) and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return float((ranks[y].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def roc_curve(labels: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(false positive rates, true positive rates) at every distinct threshold, from (0,0) to (1,1)."""
    y, s = np.asarray(labels).astype(bool), np.asarray(scores, np.float64)
    thresholds = np.unique(s)[::-1]
    tpr = [0.0] + [float((s[y] >= th).mean()) if y.any() else 0.0 for th in thresholds]
    fpr = [0.0] + [float((s[~y] >= th).mean()) if (~y).any() else 0.0 for th in thresholds]
    return np.asarray(fpr), np.asarray(tpr)


def contact_metrics(labels: np.ndarray, probs: np.ndarray, threshold: float = 0.5) -> dict[str, float]:
    """Accuracy, balanced accuracy (mean of TPR and TNR) and ROC-AUC of a binary readout."""
    y = np.asarray(labels).astype(bool)
    p = np.asarray(probs, np.float64)
    hat = p >= threshold
    tpr = float(hat[y].mean()) if y.any() else float("nan")
    tnr = float((~hat[~y]).mean()) if (~y).any() else float("nan")
    return {"acc": float((hat == y).mean()), "balanced_acc": float(np.nanmean([tpr, tnr])), "auc": roc_auc(y, p)}


class LatentSums:
    """latent_metrics over batches in bounded memory: sums of per-token FD and CD and of per-element
    smooth L1, plus per-sample FD (the mean over a sample's tokens). One batch is latent_metrics itself;
    over many, the result equals it on the concatenated arrays up to float summation order."""

    def __init__(self):
        self.fd = self.cd = self.sl1 = 0.0
        self.tokens = self.elements = 0
        self.per_sample_fd: list[np.ndarray] = []
        self.step_fd = self.step_tokens = None  # per latent step (axis 1): FD sums and token counts

    def add(self, pred: np.ndarray, target: np.ndarray) -> None:
        p, t = np.asarray(pred, np.float32), np.asarray(target, np.float32)
        if p.shape != t.shape:
            raise ValueError(f"latents differ in shape: {p.shape} vs {t.shape}")
        diff = p - t
        fd = np.linalg.norm(diff, axis=-1)  # [B, ...tokens]
        a = np.abs(diff)
        eps = np.float32(1e-8)
        cos = (p * t).sum(-1) / np.maximum(np.linalg.norm(p, axis=-1) * np.linalg.norm(t, axis=-1), eps)
        self.fd += float(fd.sum(dtype=np.float64))
        self.cd += float((1.0 - cos).sum(dtype=np.float64))
        self.sl1 += float(np.where(a < 1.0, 0.5 * diff * diff, a - 0.5).sum(dtype=np.float64))
        self.tokens += fd.size
        self.elements += diff.size
        self.per_sample_fd.append(fd.reshape(len(fd), -1).mean(1))
        if fd.ndim >= 2:
            per_step = fd.reshape(*fd.shape[:2], -1)  # [B, S, P]
            sums, counts = per_step.sum((0, 2), dtype=np.float64), np.full(fd.shape[1], per_step[:, 0].size)
            if self.step_fd is None:
                self.step_fd, self.step_tokens = sums, counts
            else:
                self.step_fd, self.step_tokens = self.step_fd + sums, self.step_tokens + counts

    def result(self) -> dict[str, float]:
        return {"fd": self.fd / self.tokens, "sl1": self.sl1 / self.elements, "cd": self.cd / self.tokens}

    def fd_per_step(self) -> list[float]:
        """Latent FD at each predicted step (the mean over every sample's tokens of that step)."""
        return [] if self.step_fd is None else (self.step_fd / self.step_tokens).tolist()


class TrajectorySums:
    """trajectory_metrics over batches in bounded memory (per-sample ADE/FDE kept, one float each)."""

    # per sample: ADE = mean over its valid (frame, joint), FDE = mean over its valid joints at the last
    # frame (NaN, then left out, when it has none); Acc counts every valid (sample, frame, joint)

    def __init__(self):
        self.ade: list[np.ndarray] = []
        self.fde: list[np.ndarray] = []
        self.hits = self.count = 0
        self.frame_err = self.frame_count = None  # per future frame: error sums and valid (sample, joint) counts

    def add(self, pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> None:
        pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
        if pred.shape != gt.shape or pred.ndim != 4 or pred.shape[-1] != 3:
            raise ValueError(f"trajectories must both be [B, T, J, 3], got {pred.shape} and {gt.shape}")
        err = np.linalg.norm(pred - gt, axis=-1)  # [B, T, J]
        v = np.ones(err.shape, bool) if valid is None else np.asarray(valid, bool)
        n = v.reshape(len(v), -1).sum(1)
        self.ade.append(np.where(n > 0, np.where(v, err, 0).reshape(len(err), -1).sum(1) / np.maximum(n, 1), np.nan))
        nl = v[:, -1].sum(1)
        self.fde.append(np.where(nl > 0, np.where(v[:, -1], err[:, -1], 0).sum(1) / np.maximum(nl, 1), np.nan))
        self.hits += int((err < ACC_THRESHOLD_M)[v].sum())
        self.count += int(v.sum())
        sums, counts = np.where(v, err, 0).sum((0, 2)), v.sum((0, 2))  # [T]
        if self.frame_err is None:
            self.frame_err, self.frame_count = sums, counts
        else:
            self.frame_err, self.frame_count = self.frame_err + sums, self.frame_count + counts

    def result(self) -> dict[str, float]:
        ade, fde = np.concatenate(self.ade), np.concatenate(self.fde)
        return {"ade": float(np.nanmean(ade)), "fde": float(np.nanmean(fde)),
                "acc": float(self.hits / self.count) if self.count else float("nan")}

    def ade_per_frame(self) -> list[float | None]:
        """The mean joint error at each future frame over every valid (sample, joint); None where none is valid."""
        if self.frame_err is None:
            return []
        return [float(e / c) if c else None for e, c in zip(self.frame_err, self.frame_count)]

    def per_sample_ade(self) -> np.ndarray:
        return np.concatenate(self.ade)
