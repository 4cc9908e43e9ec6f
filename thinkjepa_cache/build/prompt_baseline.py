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
import torch

from ..datasets import resolve_pipeline
from ..datasets.manifest import load_rows
from ..encoders.qwen import QwenThinker
from ..encoders.resolve import check_available, resolve_models
from ..infra.devices import pick_device
from ..infra.errors import SampleError, UserError
from ..infra.progress import progress_bar
from .builder import pick_dtype
from .decode import prepare_sample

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


def run_prompt_baseline(dataset: str, root, manifest, models, extra_roots: tuple, vlm: str | None, split: str,
                        limit: int | None, waypoints: int, max_new_tokens: int, device: str, progress: bool = True) -> dict:
    """Ask the VLM for each sample of a manifest split (its first `limit`); the result: the scores, the parse
    rate, every answer, and the samples that failed to decode (with why)."""
    pipe = resolve_pipeline(dataset)
    if pipe.dataset.task != "trajectory":
        raise UserError(f"--dataset {pipe.dataset.name}: the prompt-only baseline predicts hand trajectories "
                        f"(egodex, egoexo4d), not {pipe.dataset.task}")
    choice = resolve_models(pipe, models, None, vlm)
    check_available(choice, ("vlm",))
    root, rows = load_rows(pipe, root, manifest, extra_roots=extra_roots)
    picked = [(i, r) for i, r in enumerate(rows) if split == "all" or r["split"] == split][:limit]
    if not picked:
        raise UserError(f"no manifest rows in split {split!r}")
    dev = pick_device(device)
    thinker = QwenThinker(choice.vlm, pipe.vlm, dev, pick_dtype("auto", dev))
    prompt = PROMPT.format(frames=pipe.sampling.future_frames, waypoints=waypoints)
    answers, targets, valid, records, failures = [], [], [], [], {}
    with progress_bar("prompt-baseline", len(picked), progress) as advance:
        for i, row in picked:
            prep = prepare_sample(i, row, str(root), pipe)
            advance()
            if isinstance(prep, tuple):
                failures[row["sample_id"]] = prep[1]
                continue
            try:
                (text,) = thinker.generate_text(torch.from_numpy(prep.vlm[None]), [prep.clip.vlm], [prep.fps], prompt,
                                                max_new_tokens)
            except SampleError as e:  # e.g. a prompt over vlm.max_enc_tokens: recorded, the others go on
                failures[row["sample_id"]] = f"{row['sample_id']}: {e}"
                continue
            way = parse_waypoints(text, waypoints)
            tf = len(prep.clip.past)
            answers.append(way)
            targets.append(prep.targets["trajectory_camera"][tf:].astype(np.float64))
            v = prep.targets.get("trajectory_valid")
            valid.append(None if v is None else v[tf:])
            records.append({"sample_id": row["sample_id"], "parsed": way is not None, "answer": text})
    return {"dataset": pipe.dataset.name, "split": split, "prompt": prompt, "waypoints": waypoints,
            "max_new_tokens": max_new_tokens, "vlm": thinker.identity, "target": "trajectory_camera",
            **score(answers, targets, valid), "failed": failures, "answers": records}
