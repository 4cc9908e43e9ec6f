"""Evaluation: the one evaluation loop (`eval_batches`), the paper's metrics of a split, per group, the
guidance gain, the per-sample predictions table and recursive rollout at several horizons."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import torch

from ..config.settings import TrainConfig
from ..data.samples import SampleDataset, StoreData, make_loader
from ..models.kinds import uses_vlm
from ..models.predictor import GuidanceProbe
from ..tasks.metrics import LatentSums
from ..world.model import WorldModel
from .compute import autocast, to_device
from .losses import total_loss


@dataclass(frozen=True)
class EvalResult:
    """One split's evaluation: the paper's metrics (task metrics and latent distances), the mean loss,
    per-block guidance statistics of a guided model, and with keep=True the per-sample outputs."""

    split: str
    samples: int
    loss: float
    metrics: dict[str, float]
    guidance: list[dict] | None = None
    arrays: dict[str, np.ndarray] | None = None
    curves: dict[str, list] = field(default_factory=dict)  # per future step / frame (eval's JSON, not metrics.jsonl)

    def row(self) -> dict:
        """What metrics.jsonl, the checkpoints and eval-<split>.json hold."""
        out = {"split": self.split, "samples": self.samples, "loss": self.loss, **self.metrics}
        return {**out, "guidance": self.guidance} if self.guidance else out


@torch.no_grad()
def eval_batches(model: WorldModel, ds: SampleDataset, cfg: TrainConfig, device: torch.device,
                 blocks: int | None = None):
    """(batch on the device, outputs) over a dataset in store order, in eval mode: one window per
    batch, or with `blocks` that many recursive rollout blocks. The one evaluation loop."""
    was_training = model.training
    model.eval()
    loader, _ = make_loader(ds, cfg, shuffle=False, device=device)
    try:
        for batch in loader:
            batch = to_device(batch, device)
            with autocast(device, cfg):
                out = model.rollout(batch, blocks) if blocks else model(batch)
            yield batch, out
    finally:
        model.train(was_training)


def evaluate(model: WorldModel, data: StoreData, split: str, device: torch.device, cfg: TrainConfig,
             keep: bool = False, permute_vlm: int | None = None, indices: np.ndarray | None = None) -> EvalResult:
    """Metrics for one split (or the committed store indices `indices`; REFERENCE section 2), the mean
    loss and, for a guided model, per-block guidance statistics; with keep=True also the per-sample
    outputs. `permute_vlm` (a seed) feeds every sample the VLM features of another sample of the split:
    the control for the guidance gain. Latents and the task's metrics are reduced per batch, so memory
    does not grow with the split."""
    task = data.task
    ds = data.dataset(split, full_future=task.blockwise, permute_vlm=permute_vlm, indices=indices)
    blocks = data.layout.stored_future_steps // data.layout.future_steps if task.blockwise else None
    guided = model.predictor is not None and model.conditioner is not None
    if guided:
        model.predictor.probe = GuidanceProbe()
    latents, scores = LatentSums(), task.metrics(keep)
    index, loss_sum = [], 0.0
    for batch, out in eval_batches(model, ds, cfg, device, blocks):
        loss_sum += float(total_loss(out, batch, cfg, task, evaluating=True)[0]) * len(batch["index"])
        index.append(batch["index"].cpu().numpy())
        if "future_hat" in out:
            latents.add(out["future_hat"].float().cpu().numpy(), batch["future"].float().cpu().numpy())
        scores.add(batch, out)
    arrays = {"index": np.concatenate(index), **scores.arrays()}
    metrics: dict[str, float] = {}
    guidance = None
    if guided:
        guidance = model.predictor.probe.summary()
        model.predictor.probe = None
    if latents.tokens:
        arrays["latent_fd"] = np.concatenate(latents.per_sample_fd)
        metrics.update({f"{task.latent_prefix}{k}": v for k, v in latents.result().items()})
    metrics.update(scores.result())
    curves = {**({f"{task.latent_prefix}fd_per_step": latents.fd_per_step()} if latents.tokens else {}), **scores.curves()}
    n = int(len(arrays["index"]))
    return EvalResult(split, n, loss_sum / n, metrics, guidance, arrays if keep else None, curves)


def evaluate_by(model: WorldModel, data: StoreData, split: str, device: torch.device, cfg: TrainConfig,
                column: str) -> dict:
    """Every metric per value of a per-sample column (`eval --by scenario`), and their mean over the
    groups (each group weighs the same: the per-scenario mean the Physion literature reports)."""
    values, idx = data.column(column), data.indices(split)
    groups = {}
    for g in sorted(set(values[idx].tolist())):
        groups[g] = evaluate(model, data, split, device, cfg, indices=idx[values[idx] == g]).row()
    keys = [k for k, v in next(iter(groups.values())).items() if isinstance(v, float)]
    mean = {k: float(np.nanmean([groups[g][k] for g in groups])) if any(groups[g][k] == groups[g][k] for g in groups)
            else float("nan") for k in keys}
    return {"column": column, "groups": groups, "mean": mean}


def guidance_gain(model: WorldModel, data: StoreData, split: str, device: torch.device, cfg: TrainConfig,
                  own: dict, seed: int = 0) -> dict | None:
    """The task metric with each sample's own VLM features and with another sample's (permuted across
    the split); None for a model that reads no VLM features."""
    if not uses_vlm(cfg):
        return None
    permuted = evaluate(model, data, split, device, cfg, permute_vlm=seed).row()
    key, higher = data.task.selection
    gain = own[key] - permuted[key] if higher else permuted[key] - own[key]
    return {"metric": key, "higher_is_better": higher, "own": own[key], "permuted": permuted[key], "gain": gain,
            "permuted_metrics": {k: v for k, v in permuted.items() if isinstance(v, float)}}


def predictions(model: WorldModel, data: StoreData, split: str, device: torch.device, cfg: TrainConfig,
                indices: np.ndarray | None = None) -> pa.Table:
    """The predictions table: sample_id, index and the task's columns, one row per sample of the split (or
    of the store indices `indices`): what `predict` writes and Run.predict returns."""
    arrays = evaluate(model, data, split, device, cfg, keep=True, indices=indices).arrays
    idx = arrays["index"]
    own, metadata = data.task.prediction_columns(arrays)
    table = pa.table({"sample_id": data.sample_id[idx].tolist(), "index": idx.tolist(), **own})
    return table.replace_schema_metadata(metadata) if metadata else table


def rollout_eval(model: WorldModel, data: StoreData, split: str, horizons: list[int], device: torch.device,
                 cfg: TrainConfig, start: str = "boundary") -> dict:
    """Recursive rollout at each horizon H (in dense frames): latent FD/SL1/CD@H and the task's own
    (A@H, F@H, Acc@H for trajectories), streamed per horizon: bounded memory on a full test split.
    start "boundary": from the last observed steps; "clip": from the clip's first steps (release v1)."""
    lay = data.layout
    block_frames = lay.future_steps * lay.frames_per_step
    ds = data.dataset(split, full_future=True, start=start)
    avail = ds.future_steps * lay.frames_per_step
    blocks = -(-max(min(h, avail) for h in horizons) // block_frames)
    inside = [h for h in horizons if h <= avail]
    lat = {h: LatentSums() for h in inside}
    whole = LatentSums()  # every rolled-out step: the stability curve
    own = data.task.horizon_metrics(inside)
    n = 0
    for batch, out in eval_batches(model, ds, cfg, device, blocks):
        pred, true = out["future_hat"].float().cpu().numpy(), batch["future"].float().cpu().numpy()  # [B, steps, P, D]
        n += len(pred)
        for h in inside:
            steps = -(-h // lay.frames_per_step)
            lat[h].add(pred[:, :steps], true[:, :steps])
        whole.add(pred, true)
        if own is not None:
            own.add(batch, out)
    result: dict = {"split": split, "samples": n, "block_frames": block_frames, "start": start, "horizons": {}}
    for h in horizons:
        if h > avail:
            result["horizons"][str(h)] = {"skipped": f"the store holds {avail} future frames"}
            continue
        row = {f"latent_{k}": v for k, v in lat[h].result().items()}
        result["horizons"][str(h)] = {**row, **(own.result(h) if own is not None else {})}
    result["curves"] = rollout_curves(whole.fd_per_step(), lay.future_steps, own)
    return result


def rollout_curves(fd_per_step: list[float], block_steps: int, own) -> dict[str, list]:
    """The rollout's curves: latent FD per rolled-out step and per block, the stability curve (each
    block's FD over the first block's: 1 flat, rising where errors compound) and the task's per frame."""
    per_block = [float(np.mean(fd_per_step[k:k + block_steps])) for k in range(0, len(fd_per_step), block_steps)]
    curves = {"latent_fd_per_step": fd_per_step, "latent_fd_per_block": per_block,
              "stability": [b / per_block[0] if per_block[0] > 0 else float("nan") for b in per_block]}
    if own is not None and hasattr(own, "curves"):
        curves.update(own.curves())
    return curves


def action_diagnostics(model: WorldModel, data: StoreData, split: str, device: torch.device, cfg: TrainConfig,
                       start: str = "boundary", seed: int = 0, own: dict | None = None) -> dict | None:
    """What an action-conditioned predictor has learned about its actions, on a split, over its recursive
    rollout of every stored future step: the latent error (FD, SL1, CD; FD per step) of the model, of
    persistence ("nothing changes": the last observed latent held) and of the model fed another sample's
    actions (the same latents; a cyclic derangement), with the two ratios the dynamics claims are read
    from: the model's FD over persistence's (below 1: it predicts change) and the permuted actions' FD
    over the model's (above 1: it uses its actions). None for a model without actions or predictor. `own`:
    the model's row (fd, sl1, cd, fd_per_step) where the caller has just rolled out the same split (eval's
    evaluation of a blockwise task), so that rollout is not run again."""
    lay = data.layout
    if lay.action_dim == 0 or model.predictor is None:
        return None
    blocks = lay.stored_future_steps // lay.future_steps
    sums = {"persistence": LatentSums(), "permuted_actions": LatentSums()}
    permuted = data.dataset(split, full_future=True, start=start, permute_actions=seed)  # the same latents, in order
    for batch, out in eval_batches(model, permuted, cfg, device, blocks):
        true = batch["future"].float().cpu().numpy()  # [B, S, P, D]
        sums["permuted_actions"].add(out["future_hat"].float().cpu().numpy(), true)
        sums["persistence"].add(np.broadcast_to(batch["past"][:, -1:].float().cpu().numpy(), true.shape), true)
    if own is None:
        mine = LatentSums()
        for batch, out in eval_batches(model, data.dataset(split, full_future=True, start=start), cfg, device, blocks):
            mine.add(out["future_hat"].float().cpu().numpy(), batch["future"].float().cpu().numpy())
        own = {**mine.result(), "fd_per_step": mine.fd_per_step()}
    rows = {"model": own, **{name: {**s.result(), "fd_per_step": s.fd_per_step()} for name, s in sums.items()}}
    fd = {name: row["fd"] for name, row in rows.items()}
    return {**rows, "vs_persistence": fd["model"] / fd["persistence"] if fd["persistence"] > 0 else float("nan"),
            "permuted_vs_own": fd["permuted_actions"] / fd["model"] if fd["model"] > 0 else float("nan")}


def diagnostics_line(d: dict) -> str:
    """action_diagnostics in one line, for eval's and rollout's output."""
    return (f"actions (latent FD over the rollout): model {d['model']['fd']:.4f}, persistence {d['persistence']['fd']:.4f} "
            f"(model/persistence {d['vs_persistence']:.3f}), permuted actions {d['permuted_actions']['fd']:.4f} "
            f"(permuted/own {d['permuted_vs_own']:.3f})")
