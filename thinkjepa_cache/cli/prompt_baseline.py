"""`thinkjepa-cache prompt-baseline`: the zero-shot prompt-only trajectory baseline (thinkjepa_cache/prompt_baseline.py)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ..infra.errors import SampleError, UserError
from ..infra.progress import progress_bar
from .app import app
from .data_options import Dataset, ExtraRoots, Manifest, Models, Root


@app.command("prompt-baseline")
def prompt_baseline(
    dataset: Dataset,
    root: Root = None,
    manifest: Manifest = None,
    models: Models = None,
    extra_root: ExtraRoots = None,
    vlm: str = typer.Option(None, help="Override the Qwen3-VL checkpoint (hub id or folder)."),
    split: str = typer.Option("test", help="Manifest split to score: train | val | test | all."),
    limit: int = typer.Option(None, help="Only the first N samples of the split."),
    waypoints: int = typer.Option(8, help="Waypoints per hand asked for."),
    max_new_tokens: int = typer.Option(1024, help="Generation budget (thinking, then the JSON answer)."),
    device: str = typer.Option("auto", help="auto | cpu | cuda[:N]."),
    out: Path = typer.Option(Path("prompt-baseline.json"), help="Result JSON (metrics, parse rate, every answer)."),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
) -> None:
    """Ask the VLM for future hand waypoints from the observed frames; ADE/FDE/Acc and the parse rate."""
    if limit is not None and limit < 1:
        raise UserError("--limit must be >= 1")
    if waypoints < 1 or max_new_tokens < 1:
        raise UserError("--waypoints and --max-new-tokens must be >= 1")
    if split not in ("train", "val", "test", "all"):
        raise UserError(f"--split must be train, val, test or all, got {split!r}")
    import numpy as np
    import torch

    from ..build import pick_dtype
    from ..decode import prepare_sample
    from ..infra.devices import pick_device
    from ..encoders.qwen import QwenThinker
    from ..encoders.resolve import check_available, resolve_models
    from ..datasets import resolve_pipeline
    from ..prompt_baseline import PROMPT, parse_waypoints, score
    from ..manifest import load_rows

    pipe = resolve_pipeline(dataset)
    if pipe.dataset.task != "trajectory":
        raise UserError(f"--dataset {pipe.dataset.name}: the prompt-only baseline predicts hand trajectories "
                        f"(egodex, egoexo4d), not {pipe.dataset.task}")
    choice = resolve_models(pipe, models, None, vlm)
    check_available(choice, ("vlm",))
    root, rows = load_rows(pipe, root, manifest, extra_roots=tuple(extra_root or ()))
    picked = [(i, r) for i, r in enumerate(rows) if split == "all" or r["split"] == split][:limit]
    if not picked:
        raise UserError(f"no manifest rows in split {split!r}")
    dev = pick_device(device)
    thinker = QwenThinker(choice.vlm, pipe.vlm, dev, pick_dtype("auto", dev))
    prompt = PROMPT.format(frames=pipe.sampling.future_frames, waypoints=waypoints)
    answers, targets, valid, records, failures = [], [], [], [], {}
    with progress_bar("prompt-baseline", len(picked), not no_progress) as advance:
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
    result = {"dataset": pipe.dataset.name, "split": split, "prompt": prompt, "waypoints": waypoints,
              "max_new_tokens": max_new_tokens, "vlm": thinker.identity, "target": "trajectory_camera",
              **score(answers, targets, valid), "failed": failures, "answers": records}
    from ..infra.jsonio import atomic_write, json_safe

    atomic_write(out, json.dumps(json_safe(result), indent=1) + "\n")
    m = {k: result[k] for k in ("samples", "parsed", "parse_rate", "ade", "fde", "acc")}
    typer.echo("  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in m.items()))
    typer.echo(f"wrote {out}" + (f" ({len(failures)} samples failed to decode)" if failures else ""))
