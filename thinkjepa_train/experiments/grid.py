"""Experiment grids: a TOML file of named rows of `fit` options, run per seed over one store, resumably.

A grid file (pipelines/grids/*.toml, docs/grids.md) has `[grid]` (title, the paper table, seeds, the
metrics and split the table reports, optional rollout horizons), `[base]` (fit options of every row)
and `[rows.<name>]` (a label, the row's fit options, and the paper's numbers for it under `paper`).
Every option is checked as `fit` checks it before anything runs. A cell (row x seed) is one run
folder `<out>/runs/<row>/seed<k>`: `fit --resume` then the evaluation of the table's split; it is
finished when its `result.json` exists (written last, by rename), failed when `failed.json` does.
Rerunning skips finished cells, resumes interrupted ones and retries failed ones. With --workers or
--scheduler the cells run as tasks on a dask cluster (thinkjepa_cache.cluster.engine, the build's engine).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from thinkjepa_cache.build.in_memory import check_encodable
from thinkjepa_cache.cluster.engine import dask_client
from thinkjepa_cache.infra.devices import pick_device
from thinkjepa_cache.infra.errors import RuntimeFailure, UserError
from thinkjepa_cache.infra.jsonio import write_json
from thinkjepa_cache.infra.lease import Busy, run_lease
from thinkjepa_cache.infra.toml_check import check_sections, check_table, field_types, read_toml
from thinkjepa_cache.store import Store, absolute

from ..config.settings import TrainConfig, check_values
from ..data.samples import StoreData
from ..planning.options import BASELINES, PLAN_METRICS, PlanSpec
from ..planning.solvers import SOLVERS
from ..planning.worlds import check_horizon
from ..run.trained import Run
from ..tasks import horizon_metrics, lower_is_better as task_lower_is_better, reported_metrics
from ..training.fit import fit
from ..training.tracking import check_names as check_tracker_names, follow, last_step
from ..world.model import check_registered
from .planning import check_plan_env, check_plan_options, plan_cell

GRID_KEYS = {"title": str, "paper_table": str, "dataset": str, "seeds": list[int], "metrics": list[str], "split": str,
             "rollout": list[int], "by": str, "trackers": list[str]}  # [grid]: its keys and their types
ROW_KEYS = {"label", "paper"}
NOT_PER_ROW = {"store": "the grid's store is `grid run --store`", "seed": "seeds are [grid] seeds"}


def lower_is_better(metric: str) -> bool:
    """A grid metric's direction: a planning metric's from planning/options.py, the rest the tasks declare."""
    name, at, _ = metric.partition("@")
    if at and name in PLAN_METRICS:
        return PLAN_METRICS[name]
    return task_lower_is_better(metric)


@dataclass
class Row:
    name: str
    label: str
    options: dict  # fit options over the base
    paper: dict[str, float] = field(default_factory=dict)


@dataclass
class Grid:
    file: str
    title: str
    paper_table: str
    dataset: str
    seeds: list[int]
    metrics: list[str]
    split: str
    rollout: list[int]
    base: dict
    rows: list[Row]
    by: str = ""  # also every metric per value of this per-sample column (eval --by), in the table
    trackers: list[str] = field(default_factory=list)  # each cell mirrored into these, named grid/row/seed<k>
    plan: dict | None = None  # [plan] (PlanSpec's fields): each cell's run also planned in closed loop

    def config(self, row: Row, seed: int, store: str, device: str) -> TrainConfig:
        return TrainConfig(**{**self.base, **row.options, "seed": seed, "store": store, "device": device})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def load_grid(path) -> Grid:
    """Parse and validate a grid file; any bad key or value is a UserError naming the row and key."""
    path = Path(path)
    raw = read_toml(path, "grid file")
    check_sections(raw, ["grid", "base", "rows", "plan"], str(path))
    g = check_table(raw.get("grid", {}), GRID_KEYS, str(path), "grid")
    seeds, metrics, rollout = g.get("seeds", [0]), g.get("metrics", []), g.get("rollout", [])
    if not seeds or not metrics:
        raise UserError(f"{path}: [grid] needs at least one seed and one metric")
    plan = _plan(raw["plan"], str(path), metrics, rollout) if "plan" in raw else None
    # what evaluation reports: the tasks' metrics, latent distances, the loss, and `gain` (the guidance
    # gain: the selection metric with own minus permuted VLM features, guided rows only); rollout grids <m>@H

    reported, per_horizon = reported_metrics(), horizon_metrics()
    for m in metrics if plan is None else ():
        name, _, h = m.partition("@")
        ok = (name in per_horizon and h.isdigit() and int(h) in rollout) if rollout else m in reported
        if not ok:
            known = "<m>@H with m in " + ", ".join(sorted(per_horizon)) + " and H in [grid] rollout" if rollout \
                else ", ".join(sorted(reported))
            raise UserError(f"{path}: [grid] metric {m!r} is not one evaluation reports ({known})")
    base = _options(raw.get("base", {}), str(path), "base")
    rows = []
    for name, spec in (raw.get("rows") or {}).items():
        if not isinstance(spec, dict):
            raise UserError(f"{path}: rows.{name} must be a table of fit options")
        where = f"{path}: row {name!r}"
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise UserError(f"{where}: a row name is a folder name: letters, digits, '_', '.', '-' only")
        paper = spec.get("paper", {})
        if not isinstance(paper, dict) or not all(isinstance(v, (int, float)) for v in paper.values()):
            raise UserError(f"{where}: paper must be a table of metric = number")
        extra = sorted(set(paper) - set(metrics))
        if extra:
            raise UserError(f"{where}: paper.{extra[0]} is not one of the grid's metrics ({', '.join(metrics)})")
        options = _options({k: v for k, v in spec.items() if k not in ROW_KEYS}, str(path), f"rows.{name}")
        row = Row(name, str(spec.get("label", name)), options, {k: float(v) for k, v in paper.items()})
        try:
            check_registered(TrainConfig(**{**base, **row.options}).validate())
        except UserError as e:
            raise UserError(f"{where}: {e}") from None
        rows.append(row)
    if not rows:
        raise UserError(f"{path}: the grid has no rows ([rows.NAME] tables)")
    if g.get("by") and rollout:
        raise UserError(f"{path}: [grid] by groups an evaluation's metrics; a rollout grid ([grid] rollout) has none")
    try:
        trackers = check_tracker_names(g.get("trackers", []))
    except UserError as e:
        raise UserError(f"{path}: [grid] trackers: {e}") from None
    return Grid(str(path), str(g.get("title", path.stem)), str(g.get("paper_table", "")), str(g.get("dataset", "")),
                seeds, metrics, str(g.get("split", "test")), rollout, base, rows, str(g.get("by", "")), trackers, plan)


def _plan(table, where: str, metrics: list[str], rollout: list[int]) -> dict:
    """[plan], checked: PlanSpec's keys, known solvers and baselines, and metrics `<m>@<solver>` over them."""
    spec = PlanSpec(**check_table(table, field_types(PlanSpec), where, "plan"))
    known = (*SOLVERS, *BASELINES)
    bad = [s for s in spec.solvers if s not in known]
    if bad or not spec.solvers or len(set(spec.solvers)) != len(spec.solvers):
        raise UserError(f"{where}: 'plan.solvers' must be distinct names of {', '.join(known)}, got {spec.solvers}")
    if rollout:
        raise UserError(f"{where}: a grid has [grid] rollout or [plan], not both")
    check_plan_options(spec, where)
    for m in metrics:
        name, _, solver = m.partition("@")
        if name not in PLAN_METRICS or solver not in spec.solvers:
            raise UserError(f"{where}: [grid] metric {m!r}: a planning grid reports <m>@<solver> with m in "
                            f"{', '.join(PLAN_METRICS)} and a solver of plan.solvers ({', '.join(spec.solvers)})")
    return dataclasses.asdict(spec)


def _options(values: dict, where: str, section: str) -> dict:
    for key, why in NOT_PER_ROW.items():
        if key in values:
            raise UserError(f"{where}: '{section}.{key}' may not be set here ({why})")
    return check_values(values, where, section)


# ---- running ---------------------------------------------------------------------------------------
def cell_dir(out: Path, row: str, seed: int) -> Path:
    return Path(out) / "runs" / row / f"seed{seed}"


def finished_record(d: Path) -> dict | None:
    """A cell folder's result.json (its commit), or None while the cell is not finished."""
    f = d / "result.json"
    return json.loads(f.read_text()) if f.exists() else None


def cell_state(out: Path, row: str, seed: int) -> str:
    d = cell_dir(out, row, seed)
    if (d / "result.json").exists():
        return "finished"
    if (d / "failed.json").exists():
        return "failed"
    return "pending"


def log_event(out: Path, **event) -> None:
    """One line per cell start/finish/failure in <out>/grid.jsonl (appends of one short line)."""
    with open(Path(out) / "grid.jsonl", "a") as f:
        f.write(json.dumps({"time": round(time.time(), 3), **event}) + "\n")


def run_cell(grid: Grid, row: Row, seed: int, store: str, out: str, device: str) -> dict:
    """Fit (resuming) and evaluate one cell under its run folder's lease; failures are recorded, not
    raised. A finished cell (result.json) is never run again: its record is returned as it is, so a
    task that dask reruns (the worker holding its result died) does no work twice. A cell another
    process is running is left to it ({"busy": ...}). Returns the record."""
    d = cell_dir(Path(out), row.name, seed)
    d.mkdir(parents=True, exist_ok=True)
    try:
        lease = run_lease(d)
    except Busy as e:
        return {"row": row.name, "seed": seed, "busy": str(e)}
    with lease:
        done = finished_record(d)
        if done is not None:
            log_event(Path(out), event="skip", row=row.name, seed=seed, pid=os.getpid())
            return done
        return _run_cell(grid, row, seed, store, Path(out), device, lease)


def _run_cell(grid: Grid, row: Row, seed: int, store: str, out_p: Path, device: str, lease) -> dict:
    d = cell_dir(out_p, row.name, seed)
    (d / "failed.json").unlink(missing_ok=True)
    log_event(out_p, event="start", row=row.name, seed=seed, pid=os.getpid())
    t0 = time.time()
    try:
        cfg = grid.config(row, seed, store, device)
        data = StoreData(cfg)  # opened and checked once, for fit and evaluation
        fit(cfg, d, resume=True, progress=False, echo=lambda *a: None, lease=lease, data=data, trackers=grid.trackers,
            tracker_label=f"{Path(grid.file).stem}/{row.name}/seed{seed}")
        import torch

        dev = pick_device(device)
        run = Run.open(d, device=dev, data=data)
        if grid.plan is not None:
            metrics = plan_cell(PlanSpec(**grid.plan), d, str(dev))
        elif grid.rollout:
            res = run.rollout(grid.split, grid.rollout)
            metrics = {f"{k}@{h}": v for h, m in res["horizons"].items() for k, v in m.items() if isinstance(v, float)}
        else:
            scores, _ = run.scores(grid.split, gain="gain" in grid.metrics)
            metrics = {k: v for k, v in scores.items() if isinstance(v, float)}
            if "guidance_gain" in scores:
                metrics["gain"] = scores["guidance_gain"]["gain"]
            if "actions" in scores:  # what the run learned about its actions: the two ratios
                metrics.update({k: scores["actions"][k] for k in ("vs_persistence", "permuted_vs_own")})
        record = {"row": row.name, "seed": seed, "config": cfg.to_dict(), "plan": grid.plan, "split": grid.split, "metrics": metrics,
                  "wall_s": round(time.time() - t0, 2), "torch_threads": torch.get_num_threads()}
        if grid.by:
            by = run.evaluate_by(grid.split, grid.by)
            record["by"] = {"column": by["column"], "groups": {g: {k: v for k, v in m.items() if isinstance(v, float)}
                                                                for g, m in by["groups"].items()}, "mean": by["mean"]}

        with follow(d, bool(grid.trackers)) as mirror:
            mirror.log({f"grid-{grid.split}/{k}": v for k, v in metrics.items()}, last_step(d))
        lease.check()
        write_json(d / "result.json", record)  # the commit of the cell
        log_event(out_p, event="finish", row=row.name, seed=seed)
        return record
    except Exception as e:  # recorded, so the other cells go on
        line = str(e).splitlines()[0] if str(e) else type(e).__name__
        error = line if isinstance(e, (UserError, RuntimeFailure)) else f"{type(e).__name__}: {line}"
        return record_failure(out_p, row.name, seed, error, traceback.format_exc(limit=8))


def record_failure(out: Path, row: str, seed: int, error: str, trace: str = "") -> dict:
    """failed.json for a cell (the caller holds its lease, or its holder is dead) and a log line."""
    record = {"row": row, "seed": seed, "error": error, "traceback": trace}
    write_json(cell_dir(out, row, seed) / "failed.json", record)
    log_event(out, event="fail", row=row, seed=seed, error=error)
    return record


def worker_died(out: Path, row: Row, seed: int, e: BaseException) -> dict:
    """A cell whose worker died every time it ran it (dask's KilledWorker after its allowed retries):
    recorded as failed, under the cell's lease (its dead holder's lease is taken over)."""
    d = cell_dir(out, row.name, seed)
    done = finished_record(d)
    if done is not None:  # it finished before the last death
        return done
    error = (f"the dask worker running this cell died each time it ran it ({type(e).__name__}: "
             f"{str(e).splitlines()[0][:200] if str(e) else ''}); out of memory? rerun the grid to retry it")
    try:
        with run_lease(d):
            return record_failure(out, row.name, seed, error)
    except Busy as busy:
        return {"row": row.name, "seed": seed, "busy": str(busy)}


def _dask_cell(grid: Grid, row: Row, seed: int, store: str, out: str, device: str) -> dict:
    """A cell as a dask task: the worker's one thread for torch, worker k on GPU k mod count."""
    import torch
    from distributed import get_worker

    worker = get_worker()
    torch.set_num_threads(max(1, int(worker.state.nthreads)))
    index = worker.name if isinstance(worker.name, int) else 0
    return run_cell(grid, row, seed, store, out, str(pick_device(device, index)))


def check_out(grid: Grid, out: Path, store: str) -> None:
    """A finished cell must have been run with today's config: a grid edited after it ran is refused."""
    for row in grid.rows:
        for seed in grid.seeds:
            d = cell_dir(out, row.name, seed)
            record = finished_record(d)
            if record is not None:
                done = {**record["config"], "store": absolute(record["config"].get("store", ""))}  # as run_grid records it
                now = grid.config(row, seed, store, done.get("device", "auto")).to_dict()
                diff = [k for k in now if k != "device" and now[k] != done.get(k)]
                if grid.plan is not None and record.get("plan") != grid.plan:
                    raise UserError(f"{out}: row {row.name!r} seed {seed} was planned with another [plan] than the grid's "
                                    f"now; remove {d} or use another --out")
                if diff:
                    raise UserError(f"{out}: row {row.name!r} seed {seed} finished with {diff[0]} = {done.get(diff[0])!r}, "
                                    f"the grid now says {now[diff[0]]!r}; remove {d} or use another --out")


def cells(grid: Grid) -> list[tuple[Row, int]]:
    """Every (row, seed) of the grid in its order: `grid run --cell K` and `slurm grid`'s array index."""
    return [(row, seed) for row in grid.rows for seed in grid.seeds]


def run_grid(grid: Grid, store: str, out, device: str = "auto", workers: int | None = None,
             scheduler: str | None = None, echo=print, slurm=None, cell: int | None = None) -> dict[tuple[str, int], str]:
    """Run every cell that is not finished (or only cell number `cell`); returns each cell's state
    afterwards. `slurm` (a SlurmSpec): on dask workers that are Slurm jobs, their logs in OUT/slurm-logs."""
    store = absolute(store)  # each cell's run records where its store is, from any folder
    Store.open(store)  # a missing or foreign store stops the grid here, not once per cell
    if grid.plan is not None:  # and so does a store a planner cannot observe with, or a run that cannot plan

        datas = {row.name: StoreData(grid.config(row, grid.seeds[0], store, device)) for row in grid.rows}
        data = datas[grid.rows[0].name]
        pipe = data.header.pipeline
        if pipe is None or pipe.dataset.adapter != "lerobot" or not (data.task.blockwise and data.layout.action_dim):
            raise UserError(f"{grid.file}: [plan] needs an action-conditioned rollout store built from a LeRobot dataset "
                            f"(e.g. `collect` then `build --dataset pusher`); {store} is not one")
        check_encodable(pipe, f"{grid.file}: [plan]: {store}")  # what the planner's encode needs, as plan checks it
        spec = PlanSpec(**grid.plan)
        if any(s not in BASELINES for s in spec.solvers):  # each row's rollout block (a row may set future_steps)
            for name, row_data in datas.items():
                check_horizon(spec.horizon, row_data.layout, f"{grid.file}: row {name!r}: plan.horizon")
        check_plan_env(spec, f"{grid.file}: [plan]")
    if grid.by:  # and so does a column the store does not have

        StoreData(grid.config(grid.rows[0], grid.seeds[0], store, device)).column(grid.by)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    check_out(grid, out, store)
    write_json(out / "grid.json", {"grid": grid.to_dict(), "store": store})
    chosen = cells(grid)
    if cell is not None:
        if not 0 <= cell < len(chosen):
            raise UserError(f"--cell {cell}: the grid has cells 0-{len(chosen) - 1} (rows x seeds)")
        chosen = [chosen[cell]]
    todo = [(row, seed) for row, seed in chosen if cell_state(out, row.name, seed) != "finished"]
    echo(f"{grid.title}: {len(grid.rows)} rows x {len(grid.seeds)} seeds, {len(todo)} cells to run "
         f"({len(grid.rows) * len(grid.seeds) - len(todo)} finished)")

    def report(rec: dict) -> None:
        status = f"failed: {rec['error']}" if "error" in rec else f"running elsewhere: {rec['busy']}" if "busy" in rec \
            else ", ".join(f"{m} {rec['metrics'][m]:.4g}" for m in grid.metrics if m in rec["metrics"])
        echo(f"  {rec['row']} seed {rec['seed']}: {status}")

    if workers or scheduler or slurm is not None:
        logs = Path(slurm.log_dir) if slurm is not None and slurm.log_dir else out / "slurm-logs"
        with dask_client(workers, scheduler, slurm, logs, echo) as client:
            from distributed import as_completed

            futures = {client.submit(_dask_cell, grid, row, seed, store, str(out), device, pure=False,
                                     key=f"thinkjepa-grid-{row.name}-{seed}-{os.getpid()}"): (row, seed) for row, seed in todo}
            for fut in as_completed(futures):
                row, seed = futures[fut]
                try:
                    report(fut.result())
                except Exception as e:  # the task itself never raises: its worker died (KilledWorker) or left
                    report(worker_died(out, row, seed, e))
    else:
        for row, seed in todo:
            report(run_cell(grid, row, seed, store, str(out), device))
    return {(row.name, seed): cell_state(out, row.name, seed) for row in grid.rows for seed in grid.seeds}
