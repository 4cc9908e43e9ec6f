"""A run folder and its rules, in one place: what it holds (config.json, metrics.jsonl, the checkpoints
`last.*` and `best.*` of checkpoint.py, slurm-config.json, the lease), whether a folder is ours to write,
where a resume starts, and how the log is made to agree with the checkpoint resumed from. fit, Run.open,
`slurm fit`, import-release and the trackers all read and write a run through it."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.infra.jsonio import atomic_write, json_safe
from thinkjepa_cache.infra.lease import Lease, run_lease

CONFIG = "config.json"  # {"config", "layout", "task", "dims"}: what fit (or import-release) built
LOG = "metrics.jsonl"  # one JSON object per log line, appended
SLURM_CONFIG = "slurm-config.json"  # the config `slurm fit` resolved for the job it submitted


class Log:
    """Append-only JSONL metrics log; `mirror` gets each row too (the run's trackers)."""

    def __init__(self, path: Path, mirror=None):
        self.path, self.mirror = path, mirror

    def write(self, **row) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(json_safe(row), allow_nan=False) + "\n")
        if self.mirror is not None:
            self.mirror(row)


@dataclass
class Progress:
    """Where a run stands, saved in every checkpoint and restored by --resume: optimiser steps taken, the
    epoch and batch to continue from, the best selection value so far and the last evaluation's row."""

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    best: tuple[float, float] | None = None  # None: no epoch evaluated yet
    metrics: dict = field(default_factory=dict)

    def to_meta(self) -> dict:
        return {"step": self.step, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
                "best": None if self.best is None else list(self.best), "metrics": self.metrics}

    @classmethod
    def from_meta(cls, doc: dict) -> "Progress":
        best = None if doc["best"] is None else tuple(doc["best"])
        return cls(doc["step"], doc["epoch"], doc["batch_in_epoch"], best, doc["metrics"])


class RunFolder:
    """One run folder on disk (`path`), by its own records."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    # --- is it ours -------------------------------------------------------------------------------------
    def is_ours(self) -> bool:
        """Whether fit may write here: missing or empty, or a run folder by its own records (a config.json
        that fit wrote, a checkpoint record, the slurm-config.json of `slurm fit`, or only the run's lease),
        never a folder of the user's that happens to hold a config.json."""
        if not self.path.is_dir():
            return True
        names = {p.name for p in self.path.iterdir()}
        if names <= {".lease"} or "last.json" in names or "best.json" in names:
            return True
        for name, keys in ((CONFIG, {"config", "layout", "task"}), (SLURM_CONFIG, {"config"})):
            try:
                doc = json.loads((self.path / name).read_text())
            except (OSError, ValueError):
                continue
            if isinstance(doc, dict) and keys <= set(doc):
                return True
        return False

    def check_writable(self, ours: bool = True) -> None:
        """Refuse, before anything is written, an --out that is a file, or (`ours`: the writer that will take
        the lease) a folder of someone else's."""
        if self.path.exists() and not self.path.is_dir():
            raise UserError(f"--out {self.path}: is a file, not a run folder; choose another --out")
        if ours and not self.is_ours():
            raise UserError(f"--out {self.path}: the folder holds files that are not a thinkjepa run; nothing was "
                            "written there: choose a new or empty folder")

    def holds_run(self) -> bool:
        """A run (fit's or an import's) is here already."""
        return (self.path / "last.json").exists() or (self.path / CONFIG).exists()

    def lease(self) -> Lease:
        """The folder's lease, taken: one writer at a time."""
        return run_lease(self.path)

    # --- where a resume starts --------------------------------------------------------------------------
    def open(self, resume: bool) -> str | None:
        """Make the folder; the checkpoint to resume from (resume_point) when there is a run in it to
        resume, else None. A folder holding a run is refused without --resume; --resume on a folder with no
        run yet starts it (a Slurm job's first start), but on a run whose last checkpoint is gone (an epoch
        was evaluated, so one was saved) it is refused: starting again from step 0 would append a second
        run to its log."""
        out = self.path
        if (out / "last.json").exists() and not resume:
            raise UserError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
        point = self.resume_point() if resume else None
        if resume and point is None and (self.logged_an_epoch() or (out / "best.json").exists()):
            raise UserError(f"--resume: {out} holds a run but its last checkpoint (last.json, last.safetensors) is gone, "
                            "so there is nothing to resume from; restore it, or start a new run in another --out")
        out.mkdir(parents=True, exist_ok=True)
        return point

    def resume_point(self) -> str | None:
        """The checkpoint a resume restores: `last`; or `best` where a kill fell between an epoch's two saves
        (best is saved first, with the same state, so a newer best than last is that epoch's state)."""
        steps: dict[str, int | None] = {}
        for name in ("last", "best"):
            path = self.path / f"{name}.json"
            if path.is_file():
                try:
                    steps[name] = int(json.loads(path.read_text())["step"])
                except (OSError, ValueError, KeyError, TypeError):  # damage (records are written atomically), not a kill
                    steps[name] = None
        if "last" in steps and steps["last"] is None:
            return "last"  # load_meta names the damaged record; never a silent fall back to best
        if steps.get("best") is not None and steps["best"] > steps.get("last", -1):
            return "best"
        return "last" if "last" in steps else None

    # --- the log ----------------------------------------------------------------------------------------
    def log(self, mirror=None) -> Log:
        return Log(self.path / LOG, mirror)

    def logged_an_epoch(self) -> bool:
        """Whether the run's log holds an eval row (written at an epoch's end, after its checkpoint)."""
        try:
            return any('"kind": "eval"' in line for line in (self.path / LOG).read_text().splitlines())
        except OSError:
            return False

    def reconcile_log(self, log: Log, state: Progress) -> None:
        """On an accepted resume, the log made to agree with the restored checkpoint (the commit; the log row
        follows it): a last line a kill cut short is dropped, and the eval row of the epoch the checkpoint
        evaluated is written if the kill came before it."""
        path = self.path / LOG
        text = path.read_bytes() if path.is_file() else b""
        if text and not text.endswith(b"\n"):
            with open(path, "r+b") as f:
                f.truncate(text.rfind(b"\n") + 1)
        if not state.metrics:
            return
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []
        if not any(r.get("kind") == "eval" and r.get("step") == state.step for r in rows):
            log.write(step=state.step, epoch=state.epoch - 1, kind="eval", **state.metrics)

    # --- the checkpoints (checkpoint.py writes and loads them) -------------------------------------------
    def record(self, name: str) -> dict:
        """Checkpoint `name`'s record (best | last), checked (a missing or damaged one is a UserError)."""
        from .checkpoint import load_meta  # lazy: brings torch and safetensors

        return load_meta(self.path, name)

    def selected(self, checkpoint: str | None) -> str:
        """The checkpoint to open: `checkpoint` (best | last), or the run's own --select."""
        if checkpoint not in (None, "", "best", "last"):
            raise UserError(f"--checkpoint must be best or last, got {checkpoint!r}")
        return checkpoint or self.record("last")["config"].get("select", "best")

    # --- the records ------------------------------------------------------------------------------------
    def write_config(self, cfg: dict, layout: dict, task: str, dims: dict) -> None:
        atomic_write(self.path / CONFIG, json.dumps({"config": cfg, "layout": layout, "task": task, "dims": dims},
                                                    indent=1) + "\n")

    def read_config(self) -> dict:
        """config.json as fit wrote it."""
        return json.loads((self.path / CONFIG).read_text())

    def config_file(self) -> Path | None:
        """config.json, where there is one (`fit --out RUN --resume` reads the run's own)."""
        path = self.path / CONFIG
        return path if path.is_file() else None

    def write_slurm_config(self, cfg: dict) -> Path:
        self.path.mkdir(parents=True, exist_ok=True)
        path = self.path / SLURM_CONFIG
        atomic_write(path, json.dumps({"config": cfg}, indent=1) + "\n")
        return path
