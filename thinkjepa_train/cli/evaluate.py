"""`eval`: metrics of a trained run on one split, printed as a table and written to eval-<split>.json."""

from __future__ import annotations

import typer

from ..training import tracking
from ..viz.plots import per_frame_plot
from .app import app
from .run_options import Checkpoint, Device, RunDir, Split, Store, Trackers


def metrics_table(metrics: dict) -> str:
    rows = [(k, v) for k, v in metrics.items() if not k.startswith("_") and not isinstance(v, (dict, list))]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}" for k, v in rows)


def gain_line(gain: dict) -> str:
    """One line that says whether guidance does anything: the metric with own vs permuted VLM features."""
    better = "higher" if gain["higher_is_better"] else "lower"
    return (f"guidance gain ({gain['metric']}, {better} is better): own VLM features {gain['own']:.4f}, "
            f"permuted across samples {gain['permuted']:.4f}, gain {gain['gain']:+.4f}")


def by_table(by: dict, columns: tuple[str, ...]) -> str:
    """The per-group metrics as a plain table: one row per group, then their mean."""
    cols = [c for c in columns if c in by["mean"]] or list(by["mean"])
    width = max(len(str(g)) for g in [*by["groups"], "mean over groups"])
    lines = [f"{by['column']:<{width}}  samples  " + "  ".join(f"{c:>8}" for c in cols)]
    for g, m in by["groups"].items():
        lines.append(f"{g:<{width}}  {m['samples']:>7}  " + "  ".join(f"{m[c]:8.4f}" for c in cols))
    lines.append(f"{'mean over groups':<{width}}  {'':>7}  " + "  ".join(f"{by['mean'][c]:8.4f}" for c in cols))
    return "\n".join(lines)


@app.command("eval")
def evaluate_cmd(
    run: RunDir, split: Split = "test", checkpoint: Checkpoint = None, store: Store = None, device: Device = "auto",
    by: str = typer.Option(None, help="Also every metric per value of this per-sample column (scenario, task, group, "
                                      "label), and their mean over the groups."),
    trackers: Trackers = True,
) -> None:
    """Evaluate with the paper's metrics (docs/metrics.md) and the guidance gain; the per-frame curves; the
    task's plots (ROC, trajectories, per-frame-<split>.png)."""
    from ..run.trained import Run
    from ..training.evaluate import diagnostics_line

    opened = Run.open(run, checkpoint, store, device)
    cfg = opened.config
    metrics, result = opened.scores(split, by=by, keep=True)
    gain = metrics.get("guidance_gain")
    metrics.update({"run": str(run), "checkpoint": opened.checkpoint, "store": cfg.store, "task": opened.task.name,
                    "model": cfg.model, "conditioning": cfg.conditioning, "curves": result.curves})
    opened.record(f"eval-{split}.json", metrics)
    opened.task.plots(run, split, result.arrays, metrics)
    curves_png = per_frame_plot(run, split, result.curves)
    with tracking.follow(run, trackers) as mirror:
        step = tracking.last_step(run)
        mirror.log(tracking.flatten({**metrics, "kind": "eval", "split": f"eval-{split}"}), step)
        if gain is not None:
            mirror.log({f"eval-{split}/guidance_gain": gain["gain"]}, step)
        mirror.media([p for p in (curves_png, run / f"roc-{split}.png", run / f"trajectories-{split}.png") if p], "eval", step)
    typer.echo(metrics_table(metrics))
    if gain is not None:
        typer.echo(gain_line(gain))
    if "actions" in metrics:
        typer.echo(diagnostics_line(metrics["actions"]))
    if by:
        typer.echo(by_table(metrics["by"], opened.task.columns))
    typer.echo(f"wrote {run / f'eval-{split}.json'}")
