"""`grid run` and `grid table`: the paper's tables as resumable experiment grids (docs/grids.md)."""

from __future__ import annotations

from pathlib import Path

import typer

from thinkjepa_cache.cluster.engine import check_cluster_options
from thinkjepa_cache.infra.cluster_options import Cluster, SlurmConfig, SlurmPairs
from thinkjepa_cache.infra.errors import UserError

from .app import app

grid_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="Experiment grids: rows of fit options x seeds over one store.")
app.add_typer(grid_app, name="grid")


def resolve_grid_file(grid: str) -> Path:
    """A path to a grid TOML, or the name of a shipped one (main-egodex = pipelines/grids/main-egodex.toml)."""
    from thinkjepa_cache.formats.pipeline import pipeline_dir

    p = Path(grid)
    if p.is_file():
        return p
    shipped = Path(str(pipeline_dir())) / "grids"
    if (shipped / f"{grid}.toml").is_file():
        return shipped / f"{grid}.toml"
    names = sorted(f.stem for f in shipped.glob("*.toml"))
    raise UserError(f"grid {grid!r}: no such file, and not one of the shipped grids ({', '.join(names)})")


@grid_app.command("run")
def run(
    grid: str = typer.Argument(..., help="A grid TOML file, or a shipped grid's name (pipelines/grids/*.toml)."),
    store: str = typer.Option(..., help="The stage-one store every row trains on (a path or an fsspec URL)."),
    out: Path = typer.Option(..., help="Output folder: one run folder per row and seed, grid.json, grid.jsonl."),
    device: str = typer.Option("auto", help="auto | cpu | cuda[:N]; on a cluster each worker takes GPU k mod count."),
    workers: int = typer.Option(None, help="Run cells on a local dask cluster of N workers (one cell per task)."),
    scheduler: str = typer.Option(None, help="Run cells on an existing dask cluster at this scheduler address."),
    cluster: Cluster = "local", slurm_config: SlurmConfig = None, slurm: SlurmPairs = None,
    cell: int = typer.Option(None, help="Run only cell K (rows x seeds in the file's order; `slurm grid`'s array tasks)."),
) -> None:
    """Run every row x seed not finished yet (resuming interrupted ones, retrying failed ones). Exit 0: all
    finished; 1: some cells failed (listed; the others ran); 2: a bad grid, stopped before any run."""
    from ..experiments.grid import cells, load_grid, run_grid

    slurm_spec = check_cluster_options(workers, scheduler, cluster, slurm_config, slurm)
    if cell is not None and (workers or scheduler or slurm_spec):
        raise UserError("--cell runs one cell here; leave out --workers, --scheduler and --cluster slurm")
    spec = load_grid(resolve_grid_file(grid))
    states = run_grid(spec, store, out, device, workers, scheduler, echo=typer.echo, slurm=slurm_spec, cell=cell)
    if cell is not None:
        row, seed = cells(spec)[cell]
        states = {(row.name, seed): states[(row.name, seed)]}
    failed = [f"{row} seed {seed}" for (row, seed), s in states.items() if s == "failed"]
    pending = [f"{row} seed {seed}" for (row, seed), s in states.items() if s == "pending"]  # running elsewhere
    finished = len(states) - len(failed) - len(pending)
    typer.echo(f"{out}: {finished}/{len(states)} cells finished; `thinkjepa-train grid table {out}` makes the table")
    if failed:
        typer.echo("failed: " + ", ".join(failed))
    if pending:
        typer.echo("not finished (another process holds them): " + ", ".join(pending))
    if failed or pending:
        raise typer.Exit(1)


@grid_app.command("table")
def table(out: Path = typer.Argument(..., help="A grid output folder (of `grid run --out`).")) -> None:
    """The grid's table in the paper's layout (markdown and CSV, best per column marked, the paper's numbers
    beside ours) and a PNG; reads only the run folders, so it works while the grid runs."""
    from ..experiments.grid_table import write_table

    typer.echo(write_table(out))
    typer.echo(f"wrote {out / 'table.md'}, {out / 'table.csv'}, {out / 'table.png'}")
