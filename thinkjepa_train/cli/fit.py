"""`fit`: train the predictor and head from a store (defaults chain from `thinkjepa-cache build`)."""

from __future__ import annotations

from pathlib import Path

import typer

from . import app


@app.command()
def fit(
    store: Path = typer.Option(Path("cache.zarr"), help="Stage-one store."),
    task: str = typer.Option("", help="contact | trajectory | rollout (default: the store's dataset's task)."),
    model: str = typer.Option("jepa", help="jepa | vlm-only (V-JEPA input zeroed) | vlm-mlp | persistence (baselines)."),
    conditioning: str = typer.Option("film", help="film | xattn | adaln | none (the V-JEPA predictor baseline)."),
    sources: str = typer.Option("enc,ar", help="VLM streams: enc (prefill), ar (thinking tokens) or enc,ar."),
    layers: str = typer.Option("all", help="all | last | mid | comma list of stored layer numbers."),
    enc_tokens: int = typer.Option(0, help="Use only the first N prefill tokens (the release's trainer: 480); 0 = all."),
    drop_tokens: str = typer.Option("", help="think (the <think> markers), think-span (every token from <think> to </think>) or token ids to leave out."),
    traj_frame: str = typer.Option("camera", help="Trajectory target: camera (each frame's camera frame, the paper's) | world."),
    contact_head: str = typer.Option("full", help="full (observed + predicted latents) | observed (observed only)."),
    past_steps: int = typer.Option(0, help="Context latent steps (0 = all stored)."),
    future_steps: int = typer.Option(0, help="Predicted latent steps per block (0 = all stored; rollout: = past)."),
    dim: int = typer.Option(0, help="Predictor width (0 = auto)."),
    depth: int = typer.Option(0, help="Predictor depth (0 = auto)."),
    heads: int = typer.Option(0, help="Predictor heads (0 = auto)."),
    attention: str = typer.Option("causal", help="causal (frame-block-causal) | full (bidirectional, the release)."),
    guidance_init: str = typer.Option("zero", help="zero (zero-initialised output layers) | tanh-gate (the release's gates)."),
    epochs: int = typer.Option(20),
    batch_size: int = typer.Option(8),
    lr: float = typer.Option(1e-4, help="Predictor learning rate."),
    guidance_lr: float = typer.Option(0.0, help="Guidance (conditioning) learning rate; 0 = --lr."),
    head_lr: float = typer.Option(1e-3),
    weight_decay: float = typer.Option(1e-4),
    schedule: str = typer.Option("cosine", help="cosine | step | constant, after linear warmup."),
    latent_loss: str = typer.Option("mse", help="mse | l1"),
    latent_weight: float = typer.Option(1.0),
    task_weight: float = typer.Option(1.0),
    seed: int = typer.Option(0),
    device: str = typer.Option("auto", help="auto | cpu | cuda[:N]"),
    workers: int = typer.Option(0, help="DataLoader worker processes."),
    checkpoint_every: int = typer.Option(0, help="Also checkpoint every N steps (0 = epoch ends)."),
    select: str = typer.Option("best", help="best (val metric, ties by val loss) | last: the checkpoint eval uses."),
    out: Path = typer.Option(None, help="Run folder (default runs/<task>-<model or conditioning>)."),
    resume: bool = typer.Option(False, help="Continue the run in --out from its last checkpoint (start it if there is none)."),
    progress: bool = typer.Option(True),
) -> None:
    """Train; evaluates on the val split each epoch and keeps the best checkpoint by the task's metric."""
    from ..config import TrainConfig
    from ..data import StoreData
    from ..loop import fit as run_fit

    cfg = TrainConfig(store=str(store), task=task, model=model, conditioning=conditioning,
                      sources=[s.strip() for s in sources.split(",") if s.strip()], layers=layers,
                      drop_tokens=drop_tokens, contact_head=contact_head, past_steps=past_steps,
                      future_steps=future_steps, dim=dim, depth=depth, heads=heads, guidance_init=guidance_init, attention=attention, enc_tokens=enc_tokens, traj_frame=traj_frame,
                      guidance_lr=guidance_lr, select=select, epochs=epochs,
                      batch_size=batch_size, lr=lr, head_lr=head_lr, weight_decay=weight_decay, schedule=schedule,
                      latent_loss=latent_loss, latent_weight=latent_weight, task_weight=task_weight, seed=seed,
                      device=device, workers=workers, checkpoint_every=checkpoint_every).validate()
    if out is None:
        resolved = StoreData(cfg).task
        out = Path("runs") / f"{resolved}-{cfg.conditioning if cfg.model == 'jepa' else cfg.model}"
    rank, world = ddp_setup(cfg.device)
    if rank == 0:
        typer.echo(f"run folder: {out}" + (f" ({world} DDP processes)" if world > 1 else ""))
    try:
        run_fit(cfg, out, resume=resume, progress=progress, echo=typer.echo, rank=rank, world=world)
    finally:
        if world > 1:
            import torch.distributed as dist

            dist.destroy_process_group()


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
