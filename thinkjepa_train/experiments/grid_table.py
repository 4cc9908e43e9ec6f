"""`grid table`: a grid's results in the paper's layout, from the run folders' files alone (so it can run
while the grid is still running): markdown and CSV with mean +- std over the finished seeds, the best
value per column in bold, the paper's number beside ours, failed and pending cells as such, and a PNG
of bars per metric with error bars over seeds."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from thinkjepa_cache.infra.errors import UserError

from thinkjepa_cache.infra.jsonio import atomic_path, atomic_write

from ..viz.plots import pyplot, save_figure
from .grid import cell_dir, finished_record, lower_is_better


def collect(out: Path) -> tuple[dict, list[dict]]:
    """(the grid as run, one entry per row: label, per-metric values over finished seeds, errors, pending)."""
    out = Path(out)
    meta = out / "grid.json"
    if not meta.exists():
        raise UserError(f"{out}: no grid.json (not a grid output folder; run `thinkjepa-train grid run` first)")
    grid = json.loads(meta.read_text())["grid"]
    rows = []
    for row in grid["rows"]:
        values: dict[str, list[float]] = {m: [] for m in grid["metrics"]}
        by: dict[str, dict[str, list[float]]] = {}  # group -> metric -> values over seeds ([grid] by)
        errors, pending = [], 0
        for seed in grid["seeds"]:
            d = cell_dir(out, row["name"], seed)
            rec = finished_record(d)
            if rec is not None:
                for m in grid["metrics"]:
                    v = rec["metrics"].get(m)  # absent: e.g. no guidance gain for an unguided row; null: undefined
                    if v is not None and v == v:  # (an AUC, or a gain from one, on a one-class split)
                        values[m].append(float(v))
                for g, gm in {**rec.get("by", {}).get("groups", {}), **({"mean": rec["by"]["mean"]} if "by" in rec else {})}.items():
                    for m in grid["metrics"]:
                        if gm.get(m) is not None and gm[m] == gm[m]:
                            by.setdefault(g, {}).setdefault(m, []).append(float(gm[m]))
            elif (d / "failed.json").exists():
                errors.append(f"seed {seed}: {json.loads((d / 'failed.json').read_text())['error']}")
            else:
                pending += 1
        n = len(grid["seeds"])
        rows.append({"name": row["name"], "label": row["label"], "paper": row["paper"], "values": values, "by": by,
                     "errors": errors, "pending": pending, "seeds": n, "finished": n - len(errors) - pending})
    return grid, rows


def _stats(v: list[float]) -> tuple[float, float] | None:
    """(mean, sample std over seeds; 0 for one seed), None without values."""
    return (float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0) if v else None


def _cell(v: list[float]) -> str:
    s = _stats(v)
    if s is None:
        return "—"
    return f"{s[0]:.4f} ± {s[1]:.4f}" if len(v) > 1 else f"{s[0]:.4f}"


def best_per_metric(grid: dict, rows: list[dict]) -> dict[str, str]:
    best = {}
    for m in grid["metrics"]:
        scored = [(s[0], r["name"]) for r in rows if (s := _stats(r["values"][m])) is not None]
        if scored:
            best[m] = (min if lower_is_better(m) else max)(scored)[1]
    return best


def markdown(grid: dict, rows: list[dict]) -> str:
    best = best_per_metric(grid, rows)
    arrow = {m: "↓" if lower_is_better(m) else "↑" for m in grid["metrics"]}
    head = ["row"] + [h for m in grid["metrics"] for h in (f"{m} {arrow[m]}", "paper")] + ["seeds"]
    lines = [f"**{grid['title']}**" + (f" ({grid['paper_table']})" if grid["paper_table"] else "")
             + f", {grid['split']} split; mean ± std over finished seeds; bold: best of ours per column; "
             "— : no value (not finished, or not reported for this row)", "",
             "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        cells = [r["label"]]
        for m in grid["metrics"]:
            text = _cell(r["values"][m])
            cells += [f"**{text}**" if best.get(m) == r["name"] else text,
                      f"{r['paper'][m]:.3f}" if m in r["paper"] else ""]
        status = [f"{r['finished']}/{r['seeds']}"] + (["failed: " + "; ".join(r["errors"])] if r["errors"] else []) + \
            ([f"{r['pending']} pending"] if r["pending"] else [])
        cells.append(", ".join(status))
        lines.append("| " + " | ".join(cells) + " |")
    if grid.get("by"):
        lines += by_tables(grid, rows)
    return "\n".join(lines)


def by_tables(grid: dict, rows: list[dict]) -> list[str]:
    """[grid] by: per metric, a table of rows x groups (mean ± std over seeds) and the mean over groups."""
    groups = sorted({g for r in rows for g in r["by"] if g != "mean"})
    lines = []
    for m in grid["metrics"]:
        if not any(m in r["by"].get(g, {}) for r in rows for g in groups):
            continue  # not a per-group metric (the guidance gain)
        head = ["row", *groups, f"mean over {grid['by']}s"]
        lines += ["", f"**{m} per {grid['by']}**", "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
        for r in rows:
            lines.append("| " + " | ".join([r["label"], *(_cell(r["by"].get(g, {}).get(m, [])) for g in [*groups, "mean"])]) + " |")
    return lines


def write_csv(path: Path, grid: dict, rows: list[dict]) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "label", "seeds_finished", "seeds_failed", "seeds_pending"]
                   + [f"{m}_{k}" for m in grid["metrics"] for k in ("mean", "std", "paper")] + ["errors"])
        for r in rows:
            stats = []
            for m in grid["metrics"]:
                s = _stats(r["values"][m])
                stats += ["" if s is None else f"{s[0]:.6g}", "" if s is None else f"{s[1]:.6g}", r["paper"].get(m, "")]
            w.writerow([r["name"], r["label"], r["finished"], len(r["errors"]), r["pending"]]
                       + stats + ["; ".join(r["errors"])])


def plot(path: Path, grid: dict, rows: list[dict]) -> None:
    plt = pyplot()
    metrics = grid["metrics"]
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.2 * len(metrics), 3.2), squeeze=False)
    x = np.arange(len(rows))
    for ax, m in zip(axes[0], metrics):
        stats = [_stats(r["values"][m]) for r in rows]
        ax.bar(x, [s[0] if s else 0 for s in stats], yerr=[s[1] if s else 0 for s in stats], capsize=3,
               color=["C0" if s else "lightgrey" for s in stats], label="ours")
        paper = [(k, r["paper"][m]) for k, r in enumerate(rows) if m in r["paper"]]
        if paper:
            ax.scatter([k for k, _ in paper], [v for _, v in paper], color="black", marker="_", s=300, zorder=3,
                       label="paper")
        ax.set_xticks(x, [r["label"] for r in rows], rotation=30, ha="right", fontsize=7)
        ax.set_title(f"{m} ({'lower' if lower_is_better(m) else 'higher'} is better)", fontsize=8)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(grid["title"], fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)


def write_table(out) -> str:
    """Write table.md, table.csv and table.png into the grid folder; returns the markdown."""
    out = Path(out)
    grid, rows = collect(out)
    text = markdown(grid, rows)
    atomic_write(out / "table.md", text + "\n")
    write_csv(out / "table.csv", grid, rows)
    plot(out / "table.png", grid, rows)
    return text
