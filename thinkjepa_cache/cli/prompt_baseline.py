"""`thinkjepa-cache prompt-baseline`: the zero-shot prompt-only trajectory baseline (thinkjepa_cache/build/prompt_baseline.py)."""

from __future__ import annotations

from pathlib import Path

import typer

from ..infra.errors import UserError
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
    from ..infra.jsonio import write_json
    from ..build.prompt_baseline import run_prompt_baseline

    result = run_prompt_baseline(dataset, root, manifest, models, tuple(extra_root or ()), vlm, split, limit, waypoints,
                                 max_new_tokens, device, progress=not no_progress)
    write_json(out, result)
    failures = result["failed"]
    m = {k: result[k] for k in ("samples", "parsed", "parse_rate", "ade", "fde", "acc")}
    typer.echo("  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in m.items()))
    typer.echo(f"wrote {out}" + (f" ({len(failures)} samples failed to decode)" if failures else ""))
