"""`eval`: metrics of a trained run on one split, printed as a table and written to eval-<split>.json."""

from __future__ import annotations

from pathlib import Path

import typer

from . import app


def metrics_table(metrics: dict) -> str:
    rows = [(k, v) for k, v in metrics.items() if not k.startswith("_") and not isinstance(v, (dict, list))]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}" for k, v in rows)


def gain_line(gain: dict) -> str:
    """One line that says whether guidance does anything: the metric with own vs permuted VLM features."""
    better = "higher" if gain["higher_is_better"] else "lower"
    return (f"guidance gain ({gain['metric']}, {better} is better): own VLM features {gain['own']:.4f}, "
            f"permuted across samples {gain['permuted']:.4f}, gain {gain['gain']:+.4f}")


@app.command("eval")
def evaluate_cmd(
    run: Path = typer.Option(..., help="Run folder written by `fit`."),
    split: str = typer.Option("test", help="train | val | test | all"),
    checkpoint: str = typer.Option(None, help="best | last (default: the run's --select)."),
    store: Path = typer.Option(None, help="Another store of the same layout (default: the run's)."),
    device: str = typer.Option("auto"),
) -> None:
    """Evaluate with the paper's metrics (docs/metrics.md) and the guidance gain; ROC or trajectory plots."""
    from thinkjepa_cache.devices import pick_device

    from ..loop import evaluate, guidance_gain, load_run, write_json
    from ..metrics import roc_curve
    from ..plots import roc_plot, trajectory_plot

    dev = pick_device(device)
    model, data, cfg = load_run(run, checkpoint, dev, str(store) if store else None)
    result = evaluate(model, data, split, dev, cfg, keep=True)
    metrics, arrays = result.row(), result.arrays
    gain = guidance_gain(model, data, split, dev, cfg, metrics)
    metrics.update({"run": str(run), "checkpoint": checkpoint or cfg.select, "store": cfg.store, "task": data.task,
                    "model": cfg.model, "conditioning": cfg.conditioning})
    if gain is not None:
        metrics["guidance_gain"] = gain
    write_json(run / f"eval-{split}.json", metrics)
    if data.task == "contact" and len(set(arrays["label"].tolist())) == 2:
        fpr, tpr = roc_curve(arrays["label"], arrays["prob"])
        roc_plot(run, split, fpr, tpr, metrics["auc"])
    if data.task == "trajectory":
        trajectory_plot(run, split, arrays["traj_hat"], arrays["traj"])
    typer.echo(metrics_table(metrics))
    if gain is not None:
        typer.echo(gain_line(gain))
    typer.echo(f"wrote {run / f'eval-{split}.json'}")
