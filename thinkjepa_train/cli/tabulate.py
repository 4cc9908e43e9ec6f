"""`tabulate`: several runs' eval JSONs as one markdown table, like the paper's ablations."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from thinkjepa_cache.infra.errors import UserError

from .app import app


def cell(v) -> str:
    """A metric for the table; an undefined one (NaN, written as null) is '-'."""
    return "-" if v is None or v != v else f"{v:.3f}"


def table(runs: list[Path], split: str) -> str:
    rows, task = [], None
    for run in runs:
        path = run / f"eval-{split}.json"
        if not path.is_file():
            raise UserError(f"{path} is missing; run `thinkjepa-train eval --run {run} --split {split}` first")
        m = json.loads(path.read_text())
        if task and m["task"] != task:
            raise UserError(f"{run} is a {m['task']} run; the table holds {task} runs")
        task = m["task"]
        rows.append(m)
    from ..tasks import get_task

    cols = list(get_task(task).columns)
    lines = [f"| run | model | conditioning | {' | '.join(cols)} | guidance gain |", "|" + " --- |" * (len(cols) + 4)]
    for run, m in zip(runs, rows):
        g = m.get("guidance_gain")
        # own minus permuted VLM features; undefined (null) where its metric is, e.g. AUC on a one-class split
        gain = f"{g['gain']:+.3f} {g['metric']}" if g and g.get("gain") is not None and g["gain"] == g["gain"] else "-"
        lines.append(f"| {run.name} | {m['model']} | {m['conditioning']} | " + " | ".join(cell(m[c]) for c in cols)
                     + f" | {gain} |")
        by = m.get("by")
        if by:  # eval --by: a row per group, then their mean
            rows_by = [*((f"{by['column']} {g}", gm) for g, gm in by["groups"].items()), (f"mean over {by['column']}s", by["mean"])]
            for label, gm in rows_by:
                lines.append(f"| {run.name}: {label} | | | " + " | ".join(cell(gm.get(c)) for c in cols) + " | |")
    return "\n".join(lines)


@app.command()
def tabulate(
    runs: list[Path] = typer.Argument(..., help="Run folders, each evaluated with `eval` on --split."),
    split: str = typer.Option("test"),
    out: Path = typer.Option(None, help="Also write the table to this markdown file."),
) -> None:
    """Print a markdown table of the runs' metrics on one split."""
    text = table(runs, split)
    if out:
        from thinkjepa_cache.infra.jsonio import atomic_write

        atomic_write(out, text + "\n")
    typer.echo(text)
