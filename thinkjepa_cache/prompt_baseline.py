"""The zero-shot prompt-only baseline (paper supplementary, `tab:prompt_only`): the VLM sees only the
observed frames and is asked for future hand waypoints as JSON; no predictor, no training.

Each hand's waypoints are linearly interpolated over the future frames and given to all 26 joints of
that hand (the VLM is asked for one point per hand and waypoint), then scored with the paper's ADE,
FDE and Acc against the camera-frame targets (`targets/trajectory_camera`, docs/datasets.md). An
answer that does not parse is counted in the parse-success rate and left out of the metrics: it is a
result, not an error. It runs the VLM, so it belongs to stage one.
"""

from __future__ import annotations

import json
import re

import numpy as np

HANDS = ("right", "left")  # joints 0-25 are the right hand, 26-51 the left (datasets/egodex.JOINTS)
ACC_THRESHOLD_M = 0.05

PROMPT = ("These are the observed frames of an egocentric video of hands at work. Predict where the right and "
          "the left hand will be over the next {frames} frames, as {waypoints} evenly spaced waypoints per hand, "
          "in metres, in the camera frame (x right, y down, z forward). Answer with JSON only, in this form: "
          '{{"right": [[x, y, z], ...], "left": [[x, y, z], ...]}}')


def parse_waypoints(text: str, waypoints: int) -> np.ndarray | None:
    """[2, W, 3] right/left waypoints from the answer after any thinking span, or None if it does not parse.

    The last JSON object with "right" and "left" lists of `waypoints` finite [x, y, z] triples wins."""
    answer = text.split("</think>")[-1]
    for match in reversed(list(re.finditer(r"\{.*?\}\s*\]\s*\}|\{[^{}]*\}", answer, flags=re.S))):
        try:
            obj = json.loads(match.group(0))
        except json.JSONDecodeError:
            continue
        if not isinstance(obj, dict):
            continue
        try:
            way = np.array([obj[h] for h in HANDS], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            continue
        if way.shape == (2, waypoints, 3) and np.isfinite(way).all():
            return way
    return None


def interpolate(way: np.ndarray, frames: int, joints: int = 52) -> np.ndarray:
    """[2, W, 3] waypoints -> [frames, joints, 3]: linear in time over the future, per hand broadcast."""
    w = way.shape[1]
    src = np.linspace(0.0, 1.0, w) if w > 1 else np.zeros(1)
    dst = np.linspace(0.0, 1.0, frames)
    per_hand = np.stack([np.stack([np.interp(dst, src, way[h, :, c]) for c in range(3)], -1) for h in range(2)])  # [2, T, 3]
    half = joints // 2
    out = np.empty((frames, joints, 3))
    out[:, :half], out[:, half:] = per_hand[0][:, None], per_hand[1][:, None]
    return out


def score(answers: list[np.ndarray | None], targets: list[np.ndarray], valid: list[np.ndarray | None]) -> dict:
    """Parse rate and ADE/FDE/Acc (paper definitions) over the samples whose answer parsed."""
    errs, fde, hits, count = [], [], 0, 0
    for way, gt, v in zip(answers, targets, valid):
        if way is None:
            continue
        pred = interpolate(way, gt.shape[0], gt.shape[1])
        err = np.linalg.norm(pred - gt, axis=-1)  # [T, J]
        v = np.ones(err.shape, bool) if v is None else v
        if not v.any():
            continue
        errs.append(err[v].mean())
        if v[-1].any():
            fde.append(err[-1][v[-1]].mean())
        hits += int((err[v] < ACC_THRESHOLD_M).sum())
        count += int(v.sum())
    parsed = sum(a is not None for a in answers)
    nan = float("nan")
    return {"samples": len(answers), "parsed": parsed, "parse_rate": parsed / len(answers) if answers else nan,
            "ade": float(np.mean(errs)) if errs else nan, "fde": float(np.mean(fde)) if fde else nan,
            "acc": hits / count if count else nan}
