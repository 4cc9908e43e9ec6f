"""fit: one readable training loop over a stage-one store, as a recipe (FitRecipe: setup, train, save,
cleanup) over a run folder (run_folder.py: what it holds and its rules).

Resume restores weights, optimizer, RNG and the position in the epoch: with the epoch's order a function
of (seed, epoch), a resumed run ends with the same weights as an uninterrupted one.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from thinkjepa_cache.infra.devices import pick_device
from thinkjepa_cache.infra.errors import RuntimeFailure, UserError
from thinkjepa_cache.infra.lease import Lease
from thinkjepa_cache.infra.progress import progress_bar

from ..config.layout import Layout
from ..config.settings import TrainConfig
from ..data.samples import StoreData, make_loader
from ..tasks import Task
from ..viz.plots import learning_curves
from ..world.model import WorldModel, check_registered
from . import checkpoint
from .compute import autocast, precision, seed_everything, to_device
from .evaluate import evaluate
from .losses import total_loss
from .run_folder import Progress, RunFolder
from .tracking import Trackers, recorded as recorded_trackers, start as start_trackers

SMALL_EVAL_SPLIT = 30  # below this many val samples, `best` selection gets a warning


# Settings a resumed run may change: they do not change what is computed (epochs extends the schedule).
RESUME_MAY_CHANGE = {"epochs", "device", "workers", "prefetch", "in_memory", "log_every", "checkpoint_every", "select",
                     "compile"}


def lr_factor(step: int, total: int, cfg: TrainConfig, epoch: int = 0, head: bool = False) -> float:
    """Linear warmup, then cosine to zero, 10x steps, or constant. The release's schedule: no warmup, a
    constant predictor lr, and the head's lr x0.1 at epochs int(E/3) and int(2E/3) (MultiStepLR per epoch)."""
    if cfg.schedule == "release":
        return 0.1 ** sum(epoch >= m for m in (int(cfg.epochs / 3), int(cfg.epochs * 2 / 3))) if head else 1.0
    warm = cfg.warmup_steps or max(1, int(0.05 * total))
    if step < warm:
        return (step + 1) / warm
    if cfg.schedule == "cosine":
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))
    if cfg.schedule == "step":
        every = cfg.step_every or max(1, total // 3)
        return 0.1 ** ((step - warm) // every)
    return 1.0


def build_model(cfg: TrainConfig, layout: Layout, task: Task | str, device: torch.device) -> WorldModel:
    seed_everything(cfg.seed)
    model = WorldModel(cfg, layout, task).to(device)
    if cfg.compile and model.predictor is not None:
        model.predictor.compile()  # in place: parameter names (and checkpoints) unchanged
    return model


def set_action_stats(model: WorldModel, train_ds) -> None:
    """--standardise-actions: the predictor's action statistics from every latent step of the train split's
    windows ([N, steps, f*A] as the predictor reads them)."""
    rows = train_ds.store.read("targets/actions", slice(None))[train_ds.indices]  # [N, frames, A]
    per_step = rows.reshape(len(rows), -1, model.layout.action_dim).reshape(-1, model.layout.action_dim)
    model.predictor.set_action_stats(torch.from_numpy(np.asarray(per_step, np.float32)))


def make_optimizer(model: WorldModel, cfg: TrainConfig) -> torch.optim.Optimizer | None:
    """AdamW over three groups: predictor (--lr), guidance (--guidance-lr, 0 = --lr), heads (--head-lr);
    the fused kernel (one per step instead of one per tensor: 1.05x on the tiny predictor's CPU step)."""
    plan = ((model.body_parameters(), cfg.lr), (model.guidance_parameters(), cfg.guidance_lr or cfg.lr),
            (model.head_parameters(), cfg.head_lr))
    groups = [{"params": ps, "lr": lr, "base_lr": lr, "head": k == 2} for k, (ps, lr) in enumerate(plan) if ps]
    return torch.optim.AdamW(groups, weight_decay=cfg.weight_decay, fused=True) if groups else None


@dataclass(frozen=True)
class FitResult:
    """What `fit` returns: the run folder, the steps taken, the last evaluation's row ({} before one),
    and whether the run went to its last epoch (False when `stop_after` ended it)."""

    run: Path
    steps: int
    metrics: dict
    finished: bool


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
    echo(f"task {data.task.name}, model {cfg.model}, conditioning {cfg.conditioning}, {n_params / 1e6:.2f}M parameters, "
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


def train_step(model: WorldModel, opt: torch.optim.Optimizer, batch: dict, cfg: TrainConfig, device: torch.device,
               forward: torch.nn.Module | None = None, diverged=None, weight: float = 1.0, step: bool = True,
               scaler=None) -> tuple[torch.Tensor, dict, float | None]:
    """Forward (through `forward`, the DDP wrapper, when given), loss, backward of weight x loss into the
    accumulated gradients; with `step`, clipping, the optimiser step and zeroed gradients (a micro-batch
    of --grad-accum passes step=False). Returns (loss, its parts, grad norm or None). A non-finite loss
    stops before the step that would spread it into the weights; `diverged(batch)` makes that error.
    `scaler`: the fp16 gradient scaler."""
    batch = to_device(batch, device)
    with autocast(device, cfg):
        loss, parts = total_loss((forward or model)(batch), batch, cfg, model.task)
    if not bool(torch.isfinite(loss.detach())):
        opt.zero_grad(set_to_none=True)
        raise diverged(batch) if diverged is not None else RuntimeFailure("non-finite loss: training diverged")
    scaled = loss * weight
    (scaler.scale(scaled) if scaler is not None else scaled).backward()
    if not step:
        return loss, parts, None
    if scaler is not None:
        scaler.unscale_(opt)
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip) if cfg.clip > 0 else None
    if scaler is not None:
        scaler.step(opt)
        scaler.update()
    else:
        opt.step()
    opt.zero_grad(set_to_none=True)
    return loss, parts, None if grad_norm is None else float(grad_norm)


def accumulation_plan(batch_sizes: list[int], accum: int) -> list[tuple[float, bool]]:
    """Per batch of an epoch: (its weight, whether the optimiser steps after it). Groups of `accum`
    batches (the last one may be shorter) form one step, each batch weighted by its share of the group's
    samples, so a group's gradient is the gradient of the mean loss over its samples."""
    plan = []
    for lo in range(0, len(batch_sizes), accum):
        group = batch_sizes[lo:lo + accum]
        plan += [(n / sum(group), j == len(group) - 1) for j, n in enumerate(group)]
    return plan


def divergence(step: int, epoch: int, batch: dict, data: StoreData, out: Path) -> RuntimeFailure:
    """The error of a non-finite loss. The inputs were checked finite when read, so the model diverged:
    say which batch, and what to change."""
    idx = batch["index"].tolist()
    ids = ", ".join(f"{i} ({data.sample_id[i]})" for i in idx[:5])
    return RuntimeFailure(f"non-finite loss at step {step + 1} (epoch {epoch}) on samples {ids}{' ...' if len(idx) > 5 else ''} "
                          f"with finite inputs: training diverged; lower --lr or set --clip, then rerun (no checkpoint "
                          f"was written from this state; {out / 'last.json'} is the last good one, if any)")


def stop_requested(stop_file: Path, rank: int, world: int, device: torch.device) -> bool:
    """Whether the stop file exists, as rank 0 sees it, agreed by every rank (one all-reduce), so all
    ranks stop after the same step."""
    flag = float(rank == 0 and Path(stop_file).exists())
    if world == 1:
        return bool(flag)
    t = torch.tensor([flag], device=device)
    torch.distributed.all_reduce(t)
    return bool(t.item())


def check_resume(folder: RunFolder, cfg: TrainConfig, data: StoreData, point: str = "last") -> None:
    """Before anything starts (trackers included): the config of the checkpoint resumed from (`point`,
    RunFolder.open's) against this one (all but RESUME_MAY_CHANGE and the precision auto resolves later)
    and the store against the run's."""
    doc = folder.record(point)
    check_unchanged(TrainConfig.from_dict(doc["config"]).to_dict(), cfg.to_dict(), skip={"precision"})
    if doc["store"]["build"] != data.fingerprint["build"]:
        raise UserError(f"--resume: {cfg.store} is not the store this run was trained on")


def check_unchanged(saved: dict, now: dict, skip: set[str] = frozenset()) -> None:
    """Refuse a resume whose config differs from the run's in anything but RESUME_MAY_CHANGE (and `skip`)."""
    diff = [k for k in now if k not in RESUME_MAY_CHANGE | skip and now[k] != saved[k]]
    if diff:
        raise UserError(f"--resume: the config differs from the run's ({', '.join(f'{k}: run has {saved[k]!r}, now {now[k]!r}' for k in diff[:3])}"
                        f"{' ...' if len(diff) > 3 else ''}); only {', '.join(sorted(RESUME_MAY_CHANGE))} may change")


def restore_run(out: Path, model: WorldModel, opt, cfg: TrainConfig, point: str = "last") -> Progress:
    """Weights, optimizer and RNG from checkpoint `point` (RunFolder.resume_point's); returns where the run stood.
    check_resume has compared the rest of the config and the store before anything started; the
    precision `auto` resolved to needs the built model, so it is compared here."""
    doc = checkpoint.load(out, point, model, opt, restore_rng=True)
    saved = TrainConfig.from_dict(doc["config"]).precision
    if saved != "auto":  # "auto": a run saved before precision was recorded resolved
        check_unchanged({"precision": saved}, {"precision": cfg.precision})
    return Progress.from_meta(doc)


def fit(cfg: TrainConfig, out: Path, resume: bool = False, progress: bool = True, stop_after: int | None = None,
        rank: int = 0, world: int = 1, echo=print, lease: Lease | None = None, data: StoreData | None = None,
        trackers: list[str] | None = None, tracker_label: str | None = None, stop_file: Path | None = None) -> FitResult:
    """Train. `stop_after` ends the run after that many steps (tests of resume); `data` is the store
    already opened for this config (a grid cell opens it once for fit and evaluation). Rank 0 holds the
    run folder's lease for the whole run (or works under `lease`, a grid cell's). `trackers` (tracking.py)
    mirror the log under the name `tracker_label`; None: a resumed run's own, a new run none. When
    `stop_file` appears (a Slurm job near its limit: cluster.md), every rank stops after the current
    step, `last` is saved there, and fit returns unfinished: `--resume` continues bit for bit."""
    check_registered(cfg.validate())
    folder = RunFolder(out)
    folder.check_writable(ours=lease is None and rank == 0)
    recipe = FitRecipe(cfg, folder, resume, progress, stop_after, rank, world, echo, lease, data, trackers,
                       tracker_label, stop_file)
    if lease is not None or rank != 0:
        return recipe.run()
    created = not folder.path.exists()
    folder.path.mkdir(parents=True, exist_ok=True)
    try:
        with folder.lease() as held:
            recipe.lease = held
            return recipe.run()
    except BaseException:
        if created and {p.name for p in folder.path.iterdir()} <= {".lease"}:  # a refused or failed start: leave nothing
            shutil.rmtree(folder.path, ignore_errors=True)
        raise


class FitRecipe:
    """One training run, in the steps of a recipe (torchtune's): `setup` opens the store, the run folder
    (refusing a resume that does not match), the trackers, the model, optimiser and loader; `train` runs
    the epochs; `save` commits a checkpoint under the lease; `cleanup` closes the trackers. `fit` makes
    one and runs it under the run folder's lease."""

    def __init__(self, cfg: TrainConfig, folder: RunFolder, resume: bool = False, progress: bool = True,
                 stop_after: int | None = None, rank: int = 0, world: int = 1, echo=print, lease: Lease | None = None,
                 data: StoreData | None = None, trackers: list[str] | None = None, tracker_label: str | None = None,
                 stop_file: Path | None = None):
        self.cfg, self.folder, self.out, self.resume = cfg, folder, folder.path, resume
        self.progress, self.stop_after, self.rank, self.world, self.echo = progress, stop_after, rank, world, echo
        self.lease, self.data, self.trackers, self.tracker_label, self.stop_file = lease, data, trackers, tracker_label, stop_file
        self.mirror: Trackers | None = None

    def run(self) -> FitResult:
        try:
            self.setup()
            return self.train()
        finally:
            self.cleanup()

    def setup(self) -> None:
        cfg, out, rank, world = self.cfg, self.out, self.rank, self.world
        self.commit = self.lease.check if self.lease is not None else (lambda: None)
        self.device = device = pick_device(cfg.device, int(os.environ.get("LOCAL_RANK", 0)))
        self.data = data = self.data if self.data is not None else StoreData(cfg)
        self.task = task = data.task
        point = self.folder.open(self.resume)
        self.resume = resume = point is not None
        if resume:
            check_resume(self.folder, cfg, data, point)  # a refused resume starts no tracker and writes nothing
        names = (recorded_trackers(out) if resume else []) if self.trackers is None else self.trackers
        self.mirror = start_trackers(out, names, self.tracker_label or out.name, cfg.to_dict()) if rank == 0 else Trackers(out, [])
        self.model = model = build_model(cfg, data.layout, task, device)
        # auto resolved once, recorded in config.json and the checkpoints; a resume that would resolve it
        # otherwise (another kind of machine) is refused by restore_run's config check
        self.cfg = cfg = replace(cfg, precision=precision(cfg, device, model.dims["dim"]))
        self.ddp_model = wrap_ddp(model, device, world)
        self.opt = make_optimizer(model, cfg)
        self.train_ds = train_ds = data.dataset("train", full_future=task.blockwise)
        if cfg.in_memory:
            hold_in_memory(train_ds, self.echo if rank == 0 else None)
        self.loader, self.sampler = make_loader(train_ds, cfg, shuffle=True, rank=rank, world=world, device=device)
        n_epoch = len(self.sampler.order())
        sizes = [min(cfg.batch_size, n_epoch - lo) for lo in range(0, n_epoch, cfg.batch_size)]  # one epoch's batches
        self.plan = accumulation_plan(sizes, cfg.grad_accum)
        per_epoch = sum(stepped for _, stepped in self.plan)  # optimiser steps
        self.total = per_epoch * cfg.epochs
        self.scaler = torch.amp.GradScaler("cuda") if cfg.precision == "fp16" else None
        self.state = restore_run(out, model, self.opt, cfg, point) if resume else Progress()
        if resume and rank == 0:
            self.echo(f"resumed at step {self.state.step} (epoch {self.state.epoch}, batch {self.state.batch_in_epoch})")
        if not resume and cfg.standardise_actions:  # a resume restores them from its checkpoint
            set_action_stats(model, train_ds)
        if not resume and rank == 0:
            self.folder.write_config(cfg.to_dict(), data.layout.to_dict(), task.name, model.dims)
        self.log = self.folder.log(self.mirror.log_row)
        if resume and rank == 0:
            self.folder.reconcile_log(self.log, self.state)
        announce(self.echo if rank == 0 else None, cfg, data, model, len(train_ds), self.total, device)

    def save(self, name: str, at: Progress) -> None:
        """Checkpoint `name` (last | best) at `at`, as the run folder's one writer."""
        self.commit()
        checkpoint.save(self.out, name, self.model, self.opt,
                        {"config": self.cfg.to_dict(), "task": self.task.name, "layout": self.data.layout.to_dict(),
                         "world_size": self.world, **at.to_meta(), "store": self.data.fingerprint})

    def train(self) -> FitResult:
        cfg, out, rank, world, state = self.cfg, self.out, self.rank, self.world, self.state
        model, opt, data, task, log, device = self.model, self.opt, self.data, self.task, self.log, self.device
        if opt is None:  # persistence on trajectories: nothing to train, evaluate only
            self.state = state = replace(state, epoch=cfg.epochs, metrics=evaluate(model, data, cfg.eval_split, device, cfg).row())
            self.save("last", state)
            self.save("best", state)
            log.write(step=0, epoch=cfg.epochs, kind="eval", **state.metrics)
            return FitResult(out, 0, state.metrics, True)
        model.train()
        t0 = time.perf_counter()
        with progress_bar("fit", self.total, enabled=self.progress and rank == 0) as advance:
            advance(state.step)
            for epoch in range(state.epoch, cfg.epochs):
                self.sampler.set_epoch(epoch, state.batch_in_epoch * cfg.batch_size)
                self.loader.generator.manual_seed(cfg.seed * 1000 + epoch)
                for b, batch in enumerate(self.loader, start=state.batch_in_epoch):
                    weight, stepped = self.plan[b]
                    for g in opt.param_groups:
                        g["lr"] = g["base_lr"] * lr_factor(state.step, self.total, cfg, epoch, g.get("head", False))
                    loss, parts, grad_norm = train_step(model, opt, batch, cfg, device, self.ddp_model,
                                                        lambda bad: divergence(state.step, epoch, bad, data, out),
                                                        weight=weight, step=stepped, scaler=self.scaler)
                    if not stepped:
                        continue  # a micro-batch: its gradient waits for the rest of its group
                    state.step += 1
                    advance()
                    if rank == 0 and (state.step % cfg.log_every == 0 or state.step == 1):
                        log.write(step=state.step, epoch=epoch, kind="train", loss=float(loss.detach()), **parts,
                                  lr=opt.param_groups[0]["lr"], grad_norm=grad_norm, elapsed_s=round(time.perf_counter() - t0, 3))
                    if rank == 0 and cfg.checkpoint_every and state.step % cfg.checkpoint_every == 0:
                        self.save("last", replace(state, epoch=epoch, batch_in_epoch=b + 1, metrics={}))  # not evaluated yet
                    if self.stop_after is not None and state.step >= self.stop_after:
                        return FitResult(out, state.step, state.metrics, False)
                    if self.stop_file is not None and stop_requested(self.stop_file, rank, world, device):
                        if rank == 0:
                            self.save("last", replace(state, epoch=epoch, batch_in_epoch=b + 1, metrics={}))
                            self.echo(f"stopped on request ({self.stop_file} appeared): checkpointed at step {state.step}; "
                                      "`fit --resume` continues")
                        if world > 1:
                            torch.distributed.barrier()  # the checkpoint is written before any rank leaves
                        return FitResult(out, state.step, state.metrics, False)
                state.epoch, state.batch_in_epoch = epoch + 1, 0
                if rank == 0:  # the epoch's commit: best (if better), then last, then the log row (reconcile_log)
                    state.metrics = evaluate(model, data, cfg.eval_split, device, cfg).row()
                    value = task.selection_value(state.metrics)
                    if state.best is None or value > state.best:
                        state.best = value
                        self.save("best", state)
                    self.save("last", state)
                    log.write(step=state.step, epoch=epoch, kind="eval", **state.metrics)
        if world > 1:
            torch.distributed.barrier()  # rank 0 evaluates and saves last; the others wait for it
        if rank == 0:
            learning_curves(out)
            self.mirror.media([out / "curves.png", out / "guidance.png"], "plots", state.step)
            self.echo(f"done: {state.step} steps; {cfg.eval_split} " + ", ".join(
                f"{k} {v:.4g}" for k, v in state.metrics.items() if isinstance(v, float)))
        return FitResult(out, state.step, state.metrics, True)

    def cleanup(self) -> None:
        if self.mirror is not None:
            self.mirror.close()
