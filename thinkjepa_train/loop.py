"""fit / evaluate / rollout / predict: one readable training loop over a stage-one store.

A run folder holds `config.json`, `metrics.jsonl` (one JSON object per log line), checkpoints
`last.*` and `best.*` (see checkpoint.py), `eval-<split>.json`, `rollout-<split>.json` and PNG plots.
Resume restores weights, optimizer, RNG and the position in the epoch: with the epoch's order a function
of (seed, epoch), a resumed run ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from thinkjepa_cache.devices import pick_device
from thinkjepa_cache.errors import RuntimeFailure, UserError
from thinkjepa_cache.jsonio import atomic_write, json_safe
from thinkjepa_cache.lease import Lease, run_lease
from thinkjepa_cache.progress import progress_bar

from . import checkpoint
from .config import TrainConfig
from .data import StoreData, make_loader, uses_vlm
from .layout import Layout
from .losses import total_loss
from .metrics import SELECTION, LatentSums, TrajectorySums, contact_metrics
from .models.predictor import GuidanceProbe
from .models.world import WorldModel


SMALL_EVAL_SPLIT = 30  # below this many val samples, `best` selection gets a warning

# Settings a resumed run may change: they do not change what is computed (epochs extends the schedule).
RESUME_MAY_CHANGE = {"epochs", "device", "workers", "prefetch", "in_memory", "log_every", "checkpoint_every", "select"}


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def lr_factor(step: int, total: int, cfg: TrainConfig) -> float:
    """Linear warmup, then cosine to zero, 10x steps, or constant."""
    warm = cfg.warmup_steps or max(1, int(0.05 * total))
    if step < warm:
        return (step + 1) / warm
    if cfg.schedule == "cosine":
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))
    if cfg.schedule == "step":
        every = cfg.step_every or max(1, total // 3)
        return 0.1 ** ((step - warm) // every)
    return 1.0


def to_device(batch: dict, device: torch.device) -> dict:
    """Copy a (pinned, on CUDA) batch to the device; bf16 latents become float32 there, not on the host."""
    moved = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    return {k: v.float() if v.dtype == torch.bfloat16 else v for k, v in moved.items()}


def autocast(device: torch.device):
    return torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()


def build_model(cfg: TrainConfig, layout: Layout, task: str, device: torch.device) -> WorldModel:
    seed_everything(cfg.seed)
    return WorldModel(cfg, layout, task).to(device)


def make_optimizer(model: WorldModel, cfg: TrainConfig) -> torch.optim.Optimizer | None:
    """AdamW over three groups: predictor (--lr), guidance (--guidance-lr, 0 = --lr), heads (--head-lr)."""
    plan = ((model.body_parameters(), cfg.lr), (model.guidance_parameters(), cfg.guidance_lr or cfg.lr),
            (model.head_parameters(), cfg.head_lr))
    groups = [{"params": ps, "lr": lr, "base_lr": lr} for ps, lr in plan if ps]
    return torch.optim.AdamW(groups, weight_decay=cfg.weight_decay) if groups else None


class Log:
    """Append-only JSONL metrics log."""

    def __init__(self, path: Path):
        self.path = path

    def write(self, **row) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(json_safe(row), allow_nan=False) + "\n")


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

    def row(self) -> dict:
        """What metrics.jsonl, the checkpoints and eval-<split>.json hold."""
        out = {"split": self.split, "samples": self.samples, "loss": self.loss, **self.metrics}
        return {**out, "guidance": self.guidance} if self.guidance else out


@torch.no_grad()
def evaluate(model: WorldModel, data: StoreData, split: str, device: torch.device, cfg: TrainConfig,
             keep: bool = False, permute_vlm: int | None = None) -> EvalResult:
    """Metrics for one split (REFERENCE section 2), the mean loss and, for a guided model, per-block
    guidance statistics; with keep=True also the per-sample outputs. `permute_vlm` (a seed) feeds every
    sample the VLM features of another sample of the split: the control for the guidance gain."""
    was_training = model.training
    model.eval()
    ds = data.dataset(split, full_future=data.task == "rollout", permute_vlm=permute_vlm)
    loader, _ = make_loader(ds, cfg, shuffle=False, device=device)
    guided = model.predictor is not None and (model.conditioner is not None)
    if guided:
        model.predictor.probe = GuidanceProbe()
    # streamed: latents and trajectories are reduced per batch, so memory does not grow with the split
    latents, trajs = LatentSums(), TrajectorySums()
    kept: dict[str, list] = {}  # per-sample outputs, one float or one trajectory each
    loss_sum = 0.0
    for batch in loader:
        batch = to_device(batch, device)
        with autocast(device):
            out = model.rollout(batch, batch["future"].shape[1] // data.layout.future_steps) if data.task == "rollout" \
                else model(batch)
            loss_sum += float(total_loss(out, batch, cfg, data.task, evaluating=True)[0]) * len(batch["index"])
        rows = {"index": batch["index"]}
        if "future_hat" in out:
            latents.add(out["future_hat"].float().cpu().numpy(), batch["future"].float().cpu().numpy())
        if data.task == "contact":
            rows["prob"], rows["label"] = torch.sigmoid(out["logit"].float()), batch["contact"]
        if data.task == "trajectory":
            traj = (out["traj"].float(), batch["traj"], batch["traj_valid"])
            trajs.add(*(t.cpu().numpy() for t in traj))
            if keep:
                rows["traj_hat"], rows["traj"], rows["traj_valid"] = traj
        for k, v in rows.items():
            kept.setdefault(k, []).append(v.cpu().numpy())
    cat = {k: np.concatenate(v) for k, v in kept.items()}
    metrics: dict[str, float] = {}
    guidance = None
    if guided:
        guidance = model.predictor.probe.summary()
        model.predictor.probe = None
    if latents.tokens:
        cat["latent_fd"] = np.concatenate(latents.per_sample_fd)
        if data.task != "rollout":  # rollout reports them as its task metrics, fd/sl1/cd, below
            metrics.update({f"latent_{k}": v for k, v in latents.result().items()})
    if data.task == "contact":
        metrics.update(contact_metrics(cat["label"], cat["prob"]))
    elif data.task == "trajectory":
        metrics.update(trajs.result())
    elif data.task == "rollout":
        metrics.update(latents.result())
    model.train(was_training)
    n = int(len(cat["index"]))
    return EvalResult(split, n, loss_sum / n, metrics, guidance, cat if keep else None)


def selection_value(task: str, metrics: dict) -> tuple[float, float]:
    """(task metric, -loss), higher is better: a tie on the metric (common on a small val split) goes to
    the lower val loss."""
    key, higher = SELECTION[task]
    v = metrics.get(key, float("nan"))
    if isinstance(v, float) and math.isnan(v):  # e.g. AUC of a one-class split: fall back to accuracy
        v = metrics.get("acc", 0.0)
    return (v if higher else -v), -metrics.get("loss", 0.0)


def guidance_gain(model: WorldModel, data: StoreData, split: str, device: torch.device, cfg: TrainConfig,
                  own: dict, seed: int = 0) -> dict | None:
    """The task metric with each sample's own VLM features and with another sample's (permuted across
    the split); None for a model that reads no VLM features."""
    if not uses_vlm(cfg) or cfg.model == "persistence":
        return None
    permuted = evaluate(model, data, split, device, cfg, permute_vlm=seed).row()
    key, higher = SELECTION[data.task]
    gain = own[key] - permuted[key] if higher else permuted[key] - own[key]
    return {"metric": key, "higher_is_better": higher, "own": own[key], "permuted": permuted[key], "gain": gain,
            "permuted_metrics": {k: v for k, v in permuted.items() if isinstance(v, float)}}


def wrap_ddp(model: WorldModel, device: torch.device, world: int) -> torch.nn.Module:
    """The model as the training step calls it: DDP-wrapped under torchrun, itself otherwise."""
    if world == 1:
        return model
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)


def announce(echo, cfg: TrainConfig, data: StoreData, model: WorldModel, n_train: int, total: int,
             device: torch.device) -> None:
    """The run in one line (echo None: say nothing), and a warning when the eval split is too small to
    pick a best epoch on. An empty eval split stops here, on every rank, before any training."""
    n_eval = len(data.indices(cfg.eval_split))
    if echo is None:
        return
    n_params = sum(p.numel() for p in model.parameters())
    echo(f"task {data.task}, model {cfg.model}, conditioning {cfg.conditioning}, {n_params / 1e6:.2f}M parameters, "
         f"{n_train} train samples, {total} steps on {device}")
    echo(f"reads {', '.join(data.reads)}")
    if n_eval < SMALL_EVAL_SPLIT and cfg.select == "best":
        echo(f"warning: the {cfg.eval_split} split has {n_eval} samples (< {SMALL_EVAL_SPLIT}): choosing the best "
             "epoch on it is noisy (ties go to the lower val loss); --select last uses the final weights")


def hold_in_memory(ds, echo) -> None:
    """--in-memory: read the training split once into host memory, after checking that it fits."""
    need = ds.memory_bytes()
    avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    if need > 0.8 * avail:
        raise UserError(f"--in-memory: the training split takes {need / 1e9:.2f} GB, more than 80% of the "
                        f"{avail / 1e9:.2f} GB of free memory; train without --in-memory (it streams shards)")
    ds.hold_in_memory()
    if echo is not None:
        echo(f"training split held in memory: {need / 1e9:.3f} GB; batches served from this process")


def check_loss(loss: torch.Tensor, step: int, epoch: int, batch: dict, data: StoreData, out: Path) -> None:
    """A non-finite loss stops the run before the step that would spread it into the weights. The
    inputs were checked finite when read, so the model diverged: say which batch, and what to change."""
    if bool(torch.isfinite(loss.detach())):
        return
    idx = batch["index"].tolist()
    ids = ", ".join(f"{i} ({data.sample_id[i]})" for i in idx[:5])
    raise RuntimeFailure(f"non-finite loss at step {step + 1} (epoch {epoch}) on samples {ids}{' ...' if len(idx) > 5 else ''} "
                         f"with finite inputs: training diverged; lower --lr or set --clip, then rerun (no checkpoint "
                         f"was written from this state; {out / 'last.json'} is the last good one, if any)")


def open_run_folder(out: Path, resume: bool) -> bool:
    """Make the run folder; True when there is a run in it to resume. A folder holding a run is refused
    without --resume; --resume on a folder with no checkpoint starts the run."""
    if (out / "last.json").exists() and not resume:
        raise UserError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    return resume and (out / "last.json").exists()


def restore_run(out: Path, model: WorldModel, opt, cfg: TrainConfig, data: StoreData):
    """Weights, optimizer and RNG from `last`, after checking that the config (but RESUME_MAY_CHANGE)
    and the store are the run's; returns (step, epoch, batch in epoch, best, metrics)."""
    doc = checkpoint.load(out, "last", model, opt, restore_rng=True)
    saved, now = TrainConfig.from_dict(doc["config"]).to_dict(), cfg.to_dict()
    diff = [k for k in now if k not in RESUME_MAY_CHANGE and now[k] != saved[k]]
    if diff:
        raise UserError(f"--resume: the config differs from the run's ({diff[0]}: run has {saved[diff[0]]!r}, "
                        f"now {now[diff[0]]!r}); only {', '.join(sorted(RESUME_MAY_CHANGE))} may change")
    if doc["store"]["build"] != data.fingerprint["build"]:
        raise UserError(f"--resume: {cfg.store} is not the store this run was trained on")
    best = None if doc["best"] is None else tuple(doc["best"])  # null: no epoch evaluated yet
    return doc["step"], doc["epoch"], doc["batch_in_epoch"], best, doc["metrics"]


def fit(cfg: TrainConfig, out: Path, resume: bool = False, progress: bool = True, stop_after: int | None = None,
        rank: int = 0, world: int = 1, echo=print, lease: Lease | None = None) -> dict:
    """Train; returns the final summary. `stop_after` ends the run after that many steps (tests of resume).
    Rank 0 holds the run folder's lease for the whole run (or works under `lease`, a grid cell's)."""
    cfg.validate()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: is a file, not a run folder; choose another --out")
    if lease is None and rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        with run_lease(out) as held:
            return fit(cfg, out, resume, progress, stop_after, rank, world, echo, held)
    commit = lease.check if lease is not None else (lambda: None)
    device = pick_device(cfg.device, int(os.environ.get("LOCAL_RANK", 0)))
    data = StoreData(cfg)
    resume = open_run_folder(out, resume)
    model = build_model(cfg, data.layout, data.task, device)
    ddp_model = wrap_ddp(model, device, world)
    opt = make_optimizer(model, cfg)
    train_ds = data.dataset("train", full_future=data.task == "rollout")
    if cfg.in_memory:
        hold_in_memory(train_ds, echo if rank == 0 else None)
    loader, sampler = make_loader(train_ds, cfg, shuffle=True, rank=rank, world=world, device=device)
    per_epoch = -(-len(sampler.order()) // cfg.batch_size)
    total = per_epoch * cfg.epochs
    step, epoch0, start_in_epoch, best, metrics = 0, 0, 0, None, {}
    if resume:
        step, epoch0, start_in_epoch, best, metrics = restore_run(out, model, opt, cfg, data)
    elif rank == 0:
        atomic_write(out / "config.json", json.dumps({"config": cfg.to_dict(), "layout": data.layout.to_dict(),
                                                      "task": data.task, "dims": model.dims}, indent=1) + "\n")
    log = Log(out / "metrics.jsonl")
    announce(echo if rank == 0 else None, cfg, data, model, len(train_ds), total, device)

    def save(name: str, opt, meta: dict) -> None:
        commit()  # still the run folder's one writer
        checkpoint.save(out, name, model, opt, meta)

    def meta(epoch: int, batch_in_epoch: int, metrics: dict | None = None) -> dict:
        return {"config": cfg.to_dict(), "task": data.task, "layout": data.layout.to_dict(), "world_size": world, "step": step,
                "epoch": epoch, "batch_in_epoch": batch_in_epoch, "best": best, "metrics": metrics or {},
                "store": data.fingerprint}

    if opt is None:  # persistence on trajectories: nothing to train, evaluate only
        metrics = evaluate(model, data, cfg.eval_split, device, cfg).row()
        save("last", None, meta(cfg.epochs, 0, metrics))
        save("best", None, meta(cfg.epochs, 0, metrics))
        log.write(step=0, epoch=cfg.epochs, kind="eval", **metrics)
        return metrics
    model.train()
    t0 = time.perf_counter()
    with progress_bar("fit", total, enabled=progress and rank == 0) as advance:
        advance(step)
        for epoch in range(epoch0, cfg.epochs):
            sampler.set_epoch(epoch, start_in_epoch * cfg.batch_size)
            loader.generator.manual_seed(cfg.seed * 1000 + epoch)
            for b, batch in enumerate(loader, start=start_in_epoch):
                for g in opt.param_groups:
                    g["lr"] = g["base_lr"] * lr_factor(step, total, cfg)
                batch = to_device(batch, device)
                with autocast(device):
                    loss, parts = total_loss(ddp_model(batch), batch, cfg, data.task)
                check_loss(loss, step, epoch, batch, data, out)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip) if cfg.clip > 0 else None
                opt.step()
                step += 1
                advance()
                if rank == 0 and (step % cfg.log_every == 0 or step == 1):
                    log.write(step=step, epoch=epoch, kind="train", loss=float(loss.detach()), **parts,
                              lr=opt.param_groups[0]["lr"], grad_norm=float(grad_norm) if grad_norm is not None else None,
                              elapsed_s=round(time.perf_counter() - t0, 3))
                if rank == 0 and cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
                    save("last", opt, meta(epoch, b + 1))
                if stop_after is not None and step >= stop_after:
                    return {"stopped_at": step}
            start_in_epoch = 0
            if rank == 0:
                metrics = evaluate(model, data, cfg.eval_split, device, cfg).row()
                log.write(step=step, epoch=epoch, kind="eval", **metrics)
                value = selection_value(data.task, metrics)
                if best is None or value > best:
                    best = value
                    save("best", opt, meta(epoch + 1, 0, metrics))
                save("last", opt, meta(epoch + 1, 0, metrics))
    if world > 1:
        torch.distributed.barrier()  # rank 0 evaluates and saves last; the others wait for it
    if rank == 0:
        from .plots import learning_curves

        learning_curves(out)
        echo(f"done: {step} steps; {cfg.eval_split} " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()
                                                                    if isinstance(v, float)))
    return metrics


def load_run(run: Path, which: str | None, device: torch.device, store: str | None = None):
    """Model, data and config of a trained run (optionally over another store of the same layout);
    `which` None or "" is the checkpoint the run selected (its config's `select`)."""
    if not which:
        which = checkpoint.load_meta(run, "last")["config"].get("select", "best")
    doc = checkpoint.load_meta(run, which)
    cfg = TrainConfig.from_dict(doc["config"])
    if store:
        cfg.store = store
    cfg.device = str(device)
    data = StoreData(cfg)
    if data.layout.to_dict() != doc["layout"]:
        raise UserError(f"{cfg.store}: its layout differs from the one {run} was trained on")
    model = WorldModel(cfg, data.layout, data.task).to(device)
    checkpoint.load(run, which, model)
    model.eval()
    return model, data, cfg


def rollout_eval(model: WorldModel, data: StoreData, split: str, horizons: list[int], device: torch.device,
                 cfg: TrainConfig) -> dict:
    """Recursive rollout at each horizon H (in dense frames): A@H, F@H, Acc@H and latent FD/SL1/CD@H."""
    lay = data.layout
    block_frames = lay.future_steps * lay.frames_per_step
    avail = lay.stored_future_steps * lay.frames_per_step
    ds = data.dataset(split, full_future=True)
    loader, _ = make_loader(ds, cfg, shuffle=False, device=device)
    blocks = -(-max(min(h, avail) for h in horizons) // block_frames)
    inside = [h for h in horizons if h <= avail]
    lat = {h: LatentSums() for h in inside}  # streamed per horizon: bounded memory on a full test split
    traj = {h: TrajectorySums() for h in inside}
    n = 0
    for batch in loader:
        batch = to_device(batch, device)
        with autocast(device):
            out = model.rollout(batch, blocks)
        pred, true = out["future_hat"].float().cpu().numpy(), batch["future"].float().cpu().numpy()
        paths = (out["traj"].float().cpu().numpy(), batch["traj"].cpu().numpy(), batch["traj_valid"].cpu().numpy()) \
            if "traj" in out else None  # moved to the host once per batch, then cut per horizon
        n += len(pred)
        for h in inside:
            steps = -(-h // lay.frames_per_step)
            lat[h].add(pred[:, :steps], true[:, :steps])
            if paths is not None:
                traj[h].add(*(a[:, :h] for a in paths))
    result: dict = {"split": split, "samples": n, "block_frames": block_frames, "horizons": {}}
    for h in horizons:
        if h > avail:
            result["horizons"][str(h)] = {"skipped": f"the store holds {avail} future frames"}
            continue
        row = {f"latent_{k}": v for k, v in lat[h].result().items()}
        if traj[h].count:
            m = traj[h].result()
            row.update({"A": m["ade"], "F": m["fde"], "Acc": m["acc"]})
        result["horizons"][str(h)] = row
    return result


def write_json(path: Path, obj: dict) -> None:
    atomic_write(path, json.dumps(json_safe(obj), indent=1, allow_nan=False) + "\n")
