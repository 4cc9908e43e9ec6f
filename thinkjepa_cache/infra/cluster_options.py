"""Options that choose the dask cluster, shared by `build` and `thinkjepa-train grid run`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

Cluster = Annotated[str, typer.Option(help="local (--workers N, or an existing --scheduler) | slurm: worker jobs "
                                           "submitted through dask-jobqueue (docs/distributed.md, Slurm).")]
SlurmConfig = Annotated[Optional[Path], typer.Option(help="With --cluster slurm: a TOML file with a [slurm] table "
                                                          "(partition, account, time, cores, memory, gpus, jobs, extra, env, python, wait).")]
SlurmPairs = Annotated[Optional[list[str]], typer.Option("--slurm", help="With --cluster slurm: KEY=VALUE over "
                                                                         "--slurm-config (repeatable), e.g. --slurm partition=gpu --slurm gpus=1.")]
