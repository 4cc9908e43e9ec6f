"""`eval`: metrics of a trained run on one split, printed as a table and written to eval-<split>.json."""

from __future__ import annotations

from pathlib import Path

import typer

from . import app


def metrics_table(metrics: dict) -> str:
    rows = [(k, v) for k, v in metrics.items() if not k.startswith("_")]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}" for k, v in rows)


@app.command("eval")
def evaluate_cmd(
    run: Path = typer.Option(..., help="Run folder written by `fit`."),
    split: str = typer.Option("test", help="train | val | test | all"),
    checkpoint: str = typer.Option("best", help="best | last"),
    store: Path = typer.Option(None, help="Another store of the same layout (default: the run's)."),
    device: str = typer.Option("auto"),
) -> None:
    """Evaluate with the paper's metrics (docs/metrics.md); ROC or trajectory plots beside the JSON."""
    from thinkjepa_cache.devices import pick_device

    from ..loop import evaluate, load_run, write_json
    from ..metrics import roc_curve
    from ..plots import roc_plot, trajectory_plot

    dev = pick_device(device)
    model, data, cfg = load_run(run, checkpoint, dev, str(store) if store else None)
    metrics = evaluate(model, data, split, dev, cfg, keep=True)
    arrays = metrics.pop("_arrays")
    metrics.update({"run": str(run), "checkpoint": checkpoint, "store": cfg.store, "task": data.task,
                    "model": cfg.model, "conditioning": cfg.conditioning})
    write_json(run / f"eval-{split}.json", metrics)
    if data.task == "contact" and len(set(arrays["label"].tolist())) == 2:
        fpr, tpr = roc_curve(arrays["label"], arrays["prob"])
        roc_plot(run, split, fpr, tpr, metrics["auc"])
    if data.task == "trajectory":
        trajectory_plot(run, split, arrays["traj_hat"], arrays["traj"])
    typer.echo(metrics_table(metrics))
    typer.echo(f"wrote {run / f'eval-{split}.json'}")
