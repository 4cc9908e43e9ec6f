"""`fit`: train the predictor and head from a store (defaults chain from `thinkjepa-cache build`).

Its options are TrainConfig's fields (names, defaults and help come from config.py, nowhere else),
plus --config, --out, --resume and --progress. Precedence: TrainConfig's defaults, then the --config
file (TOML, or a run folder's config.json), then the flags given on the command line.
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path
from typing import Optional

import typer

from ..config.settings import TrainConfig
from ..models.kinds import model_kind
from .app import app


def _config_option(f: dataclasses.Field) -> inspect.Parameter:
    """One typer option per config field; None means "not given", so a --config file is not overridden."""
    default = TrainConfig.defaults()[f.name]
    kind = str if isinstance(default, list) else type(default)
    shown = ",".join(default) if isinstance(default, list) else default if default != "" else "''"
    return inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, annotation=Optional[kind],
                             default=typer.Option(None, help=f.metadata["help"], show_default=str(shown)))


def _fit(config: Optional[Path], out: Optional[Path], resume: bool, progress: bool, tracker: Optional[list[str]],
         **flags) -> None:
    """Train; evaluates on the val split each epoch and keeps the best checkpoint by the task's metric."""
    import os

    from ..training.tracking import check_names
    from ..training.fit import fit as run_fit
    from ..training.run_folder import RunFolder

    if resume and config is None and out is not None:
        config = RunFolder(out).config_file()  # `fit --out RUN --resume`: the run's own config; flags still checked against it
    cfg = resolve_config(config, flags)
    trackers = None if tracker is None else check_names([n for t in tracker for n in t.split(",")])
    out = out or default_out(cfg)
    stop_file = os.environ.get("THINKJEPA_STOP_FILE")  # set by `slurm fit`'s job script
    rank, world = ddp_setup(cfg.device)
    if rank == 0:
        typer.echo(f"run folder: {out}" + (f" ({world} DDP processes)" if world > 1 else ""))
    try:
        run_fit(cfg, out, resume=resume, progress=progress, echo=typer.echo, rank=rank, world=world, trackers=trackers,
                stop_file=Path(stop_file) if stop_file else None)
    finally:
        if world > 1:
            import torch.distributed as dist

            dist.destroy_process_group()


def resolve_config(config: Optional[Path], flags: dict) -> TrainConfig:
    """TrainConfig's defaults, then the --config file, then the flags given; validated."""
    from ..config.settings import check_values
    from ..world.model import check_registered

    from thinkjepa_cache.store import absolute

    values = TrainConfig.from_file(config) if config is not None else {}
    values.update(check_values({k: v for k, v in flags.items() if v is not None}, "fit"))
    cfg = check_registered(TrainConfig(**values).validate())
    if cfg.store:  # recorded as an absolute path: the run opens its store from any folder
        cfg.store = absolute(cfg.store)
    return cfg


def default_out(cfg: TrainConfig) -> Path:
    """runs/<task>-<conditioning or model>: the task from --task or the store's header (fit opens the store)."""
    from thinkjepa_cache.store import Store

    from ..data.samples import resolve_task

    task = cfg.task or resolve_task(cfg, Store.open(cfg.store)).name
    return Path("runs") / f"{task}-{model_kind(cfg).run_name(cfg)}"


def fit(**kwargs) -> None:
    _fit(**kwargs)


fit.__doc__ = _fit.__doc__
fit.__signature__ = inspect.Signature(
    [inspect.Parameter("config", inspect.Parameter.KEYWORD_ONLY, annotation=Optional[Path],
                       default=typer.Option(None, help="Settings file: TOML of these options' names (underscores), "
                                                       "or a run folder's config.json; flags override it."))]
    + [_config_option(f) for f in dataclasses.fields(TrainConfig)]
    + [inspect.Parameter("out", inspect.Parameter.KEYWORD_ONLY, annotation=Optional[Path],
                         default=typer.Option(None, help="Run folder (default runs/<task>-<conditioning or model>).")),
       inspect.Parameter("resume", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                         default=typer.Option(False, help="Continue the run in --out from its last checkpoint, with its own config.json "
                                                         "(no other flag needed; one that would change the run is refused); "
                                                         "a folder with no run yet starts it.")),
       inspect.Parameter("progress", inspect.Parameter.KEYWORD_ONLY, annotation=bool, default=typer.Option(True)),
       inspect.Parameter("tracker", inspect.Parameter.KEYWORD_ONLY, annotation=Optional[list[str]],
                         default=typer.Option(None, help="Mirror the run into tensorboard | wandb | mlflow (repeatable; "
                                                         "none by default; a resumed run continues its own; none: off). "
                                                         "docs/train.md#trackers"))])
app.command()(fit)


def ddp_setup(device: str) -> tuple[int, int]:
    """(rank, world size): under torchrun (WORLD_SIZE set) join the process group, gloo on CPU, nccl on CUDA."""
    import os

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1
    import torch
    import torch.distributed as dist

    cuda = torch.cuda.is_available() and device != "cpu"
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group("nccl" if cuda else "gloo")
    return dist.get_rank(), world
