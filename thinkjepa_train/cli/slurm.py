"""`slurm fit` and `slurm grid`: write an sbatch script for a run (torchrun across the job's nodes) or a
grid (one array task per cell), submit it, print the job id; `--dry-run` prints the script instead."""

from __future__ import annotations

import shlex
import subprocess
from pathlib import Path

import typer

from thinkjepa_cache.infra.cluster_options import SlurmConfig, SlurmPairs
from thinkjepa_cache.infra.errors import UserError

from .app import app

slurm_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                        help="Submit a fit or a grid to Slurm as a batch job (docs/distributed.md, Slurm).")
app.add_typer(slurm_app, name="slurm")

PASS_THROUGH = {"allow_extra_args": True, "ignore_unknown_options": True}


def header(spec, name: str, log: Path, nodes: int, cpus: int, more: list[str]) -> list[str]:
    """The #SBATCH lines of one job (one task per node), then the environment line."""
    from thinkjepa_cache.cluster.slurm import directives

    lines = ["#!/bin/bash", f"#SBATCH --job-name={name}", f"#SBATCH --nodes={nodes}", "#SBATCH --ntasks-per-node=1",
             f"#SBATCH --cpus-per-task={cpus}", f"#SBATCH --mem={spec.memory}", f"#SBATCH --output={log}",
             "#SBATCH --open-mode=append"]
    if spec.gpus:
        lines.append(f"#SBATCH --gpus-per-node={spec.gpus}")
    lines += [f"#SBATCH {d}" for d in [*more, *directives(spec)]]
    return lines + ["", "set -uo pipefail", *([spec.env] if spec.env else [])]


def fit_script(spec, run: Path) -> str:
    """The job: torchrun on every node (static rendezvous at the first node), fit --resume from the run's
    config; SIGUSR1 to the batch shell (sent `signal_seconds` before the time limit, or by
    `scancel --signal=USR1 --batch`) makes fit checkpoint at the next step, then the job requeues itself."""
    run = run.resolve()
    procs = spec.procs_per_node or max(1, spec.gpus)
    cpus = max(spec.cores, procs)
    if "\n" in str(run):
        raise UserError(f"slurm fit --out {str(run)!r}: a run folder with a newline in its path cannot be an #SBATCH "
                        "--output line; choose another --out")
    # per node, srun starts `bash -c NODE python ARGS...`: the node's own rank is expanded there, and every
    # path reaches torchrun as its own argv word (shlex-quoted once, by this batch shell), never re-parsed
    node = (f'exec "$1" -m torch.distributed.run --nproc-per-node {procs} --nnodes "$SLURM_NNODES" '
            '--node-rank "$SLURM_NODEID" --master-addr "$MASTER_ADDR" --master-port "$MASTER_PORT" "${@:2}"')
    argv = [spec.python_exe, "-m", "thinkjepa_train", "fit", "--config", str(run / "slurm-config.json"), "--out", str(run),
            "--resume", "--no-progress"]
    more = ["--requeue", *([f"--signal=B:USR1@{spec.signal_seconds}"] if spec.signal_seconds else [])]
    lines = header(spec, "thinkjepa-fit", run / "slurm-%j.out", spec.nodes, cpus, more)
    lines += [
        f"export THINKJEPA_STOP_FILE={shlex.quote(str(run / 'STOP'))}",
        'rm -f "$THINKJEPA_STOP_FILE"',
        'export MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)',
        "export MASTER_PORT=$((20000 + SLURM_JOB_ID % 20000))",
        'echo "thinkjepa: job $SLURM_JOB_ID (restart ${SLURM_RESTART_COUNT:-0}) on $SLURM_JOB_NODELIST, '
        'rendezvous $MASTER_ADDR:$MASTER_PORT"',
        "trap 'echo \"thinkjepa: USR1: checkpointing at the next step\"; touch \"$THINKJEPA_STOP_FILE\"' USR1",
        f"srun --kill-on-bad-exit=1 bash -c {shlex.quote(node)} thinkjepa-node {shlex.join(argv)} &",
        "child=$!",
        'while true; do wait "$child"; rc=$?; kill -0 "$child" 2>/dev/null || break; done  # a trap interrupts wait',
        'if [ -f "$THINKJEPA_STOP_FILE" ]; then',
        '  echo "thinkjepa: checkpointed; requeueing job $SLURM_JOB_ID"',
        '  scontrol requeue "$SLURM_JOB_ID"',
        "fi",
        'exit "$rc"',
    ]
    return "\n".join(lines) + "\n"


def submit(script: str, path: Path, dry_run: bool) -> str | None:
    """Write the script; unless dry_run, sbatch it and return the job id."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(script)
    if dry_run:
        typer.echo(script, nl=False)
        return None
    out = subprocess.run(["sbatch", "--parsable", str(path)], capture_output=True, text=True)
    if out.returncode != 0:
        raise UserError(f"sbatch {path}: {(out.stderr or out.stdout).strip().splitlines()[-1]}")
    return out.stdout.strip().split(";")[0]


def spec_from(slurm_config, slurm, dry_run: bool):
    """The job options, checked; and unless dry_run, sbatch and the partition against the cluster."""
    from thinkjepa_cache.cluster.slurm import SlurmSpec, check_slurm

    spec = SlurmSpec.from_options(slurm_config, slurm)
    if not dry_run:
        check_slurm(spec, dask=False)
    return spec


@slurm_app.command("fit", context_settings=PASS_THROUGH)
def slurm_fit(
    ctx: typer.Context,
    slurm_config: SlurmConfig = None, slurm: SlurmPairs = None,
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the sbatch script (written to RUN/slurm-fit.sbatch); submit nothing."),
) -> None:
    """Any `fit` options (--out required) after these: the run's config is resolved and checked here,
    saved as RUN/slurm-config.json, and the job runs `fit --resume` from it, so a requeued or preempted
    job continues. Nodes, processes, GPUs, time and the rest: --slurm KEY=VALUE (nodes, procs_per_node,
    gpus, cores, memory, time, partition, account, extra, env, python, signal_seconds)."""
    from ..training.run_folder import RunFolder
    from .fit import resolve_config

    cmd = typer.main.get_command(app).commands["fit"]
    with cmd.make_context("fit", list(ctx.args)) as fctx:
        params = dict(fctx.params)
    out = params.pop("out")
    if out is None:
        raise UserError("slurm fit needs --out RUN (the run folder every node sees)")
    for name in ("resume", "progress", "tracker"):
        params.pop(name)
    config = params.pop("config")
    cfg = resolve_config(config, params)
    spec = spec_from(slurm_config, slurm, dry_run)
    out = Path(out)
    RunFolder(out).write_slurm_config(cfg.to_dict())
    job = submit(fit_script(spec, out), out / "slurm-fit.sbatch", dry_run)
    if job:
        typer.echo(f"submitted job {job}: {out / 'slurm-fit.sbatch'}; log {out / f'slurm-{job}.out'}; "
                   f"`scancel {job}` stops it, `scancel --signal=USR1 --batch {job}` checkpoints and requeues it")


@slurm_app.command("grid")
def slurm_grid(
    grid: str = typer.Argument(..., help="A grid TOML file, or a shipped grid's name."),
    store: str = typer.Option(..., help="The store every row trains on (on a filesystem every node sees, or a URL)."),
    out: Path = typer.Option(..., help="The grid's output folder."),
    device: str = typer.Option("auto", help="auto | cpu | cuda[:N]."),
    slurm_config: SlurmConfig = None, slurm: SlurmPairs = None,
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the sbatch script; submit nothing."),
) -> None:
    """One job array, one task per cell not yet finished: `grid run --cell K` (the same resume and
    failure records as `grid run`); then `grid table OUT`."""
    from ..experiments.grid import cells, load_grid
    from .grid import resolve_grid_file

    path = resolve_grid_file(grid).resolve()
    spec_grid = load_grid(path)
    spec = spec_from(slurm_config, slurm, dry_run)
    out = out.resolve()
    n = len(cells(spec_grid))
    cmd = shlex.join([spec.python_exe, "-m", "thinkjepa_train", "grid", "run", str(path), "--store", store, "--out",
                      str(out), "--device", device]) + ' --cell "$SLURM_ARRAY_TASK_ID"'
    lines = header(spec, "thinkjepa-grid", out / "slurm-logs" / "cell-%a-%A.out", 1, spec.cores, [f"--array=0-{n - 1}"])
    script = "\n".join([*lines, cmd]) + "\n"
    (out / "slurm-logs").mkdir(parents=True, exist_ok=True)
    job = submit(script, out / "slurm-grid.sbatch", dry_run)
    if job:
        typer.echo(f"submitted array job {job} ({n} cells): {out / 'slurm-grid.sbatch'}; then "
                   f"`thinkjepa-train grid table {out}`")
