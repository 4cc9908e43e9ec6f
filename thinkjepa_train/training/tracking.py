"""Optional mirrors of a run in TensorBoard, Weights & Biases or MLflow (`fit --tracker NAME`).

metrics.jsonl stays the run's record; a tracker gets a copy of every row (train losses, eval metrics,
the per-block guidance statistics), eval's results and the plots and rendered media. Each tracker's run
id is saved in RUN/trackers.json, so `fit --resume` and later `eval`, `rollout` and `render` write into
the same tracker run. None is on unless asked for; one that cannot start is a one-line error before any
training; one that fails later is switched off for that command with one warning (never a crash).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.infra.jsonio import atomic_write

from .run_folder import RunFolder

STATE_FILE = "trackers.json"
PACKAGES = {"tensorboard": ("tensorboard", "tensorboard"), "wandb": ("wandb", "wandb"), "mlflow": ("mlflow", "mlflow")}
PROJECT = "thinkjepa"  # W&B project and MLflow experiment, unless WANDB_PROJECT / MLFLOW_EXPERIMENT_NAME say otherwise


def check_names(names: list[str]) -> list[str]:
    """The tracker names, checked: known, and their package importable (`none` alone means no tracker)."""
    import importlib.util

    names = [n.strip() for n in names if n.strip()]
    if names == ["none"]:
        return []
    for n in names:
        if n not in PACKAGES:
            raise UserError(f"--tracker {n!r}: known trackers are {', '.join(PACKAGES)} (or none)")
        module, extra = PACKAGES[n]
        if importlib.util.find_spec(module) is None:
            raise UserError(f"--tracker {n}: the {module} package is not installed (pip install 'thinkjepa[{extra}]')")
    if len(set(names)) != len(names):
        raise UserError(f"--tracker given twice: {names}")
    return names


def flatten(row: dict) -> dict[str, float]:
    """A metrics.jsonl row as tracker keys: train/loss, val/auc, val/guidance/block3/ratio, ... (numbers only)."""
    kind = row.get("kind")
    prefix = "train" if kind == "train" else row.get("split", kind or "eval")
    out: dict[str, float] = {}
    for k, v in row.items():
        if k in ("kind", "split", "step", "epoch"):
            continue
        if k == "guidance" and isinstance(v, list):
            for g in v:
                out.update({f"{prefix}/guidance/block{g['block']}/{gk}": gv for gk, gv in g.items()
                            if gk != "block" and _number(gv)})
        elif k == "actions" and isinstance(v, dict):  # action_diagnostics: each one's errors and the two ratios
            out.update({f"{prefix}/actions/{name}/{mk}": float(mv) for name, m in v.items() if isinstance(m, dict)
                        for mk, mv in m.items() if _number(mv)})
            out.update({f"{prefix}/actions/{name}": float(m) for name, m in v.items() if _number(m)})
        elif _number(v):
            out[f"{prefix}/{k}"] = float(v)
    if "epoch" in row:
        out["epoch"] = float(row["epoch"])
    return out


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class Tracker:
    """One tracker: started (or continued from its saved state), then values and media by step."""

    name = ""

    def __init__(self, run: Path, label: str, config: dict, state: dict):
        self.state = dict(state)

    def log(self, values: dict[str, float], step: int) -> None:
        raise NotImplementedError

    def media(self, path: Path, key: str, step: int) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


def _video_strip(path: Path):
    """Up to 4 evenly spaced frames of a GIF or mp4, side by side: [H, 4W, 3] uint8 (TensorBoard's image)."""
    import numpy as np

    if path.suffix == ".gif":
        from PIL import Image, ImageSequence

        with Image.open(path) as im:
            frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
    else:
        import av

        with av.open(str(path)) as c:
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    pick = np.unique(np.linspace(0, len(frames) - 1, min(4, len(frames))).round().astype(int))
    return np.concatenate([frames[k] for k in pick], axis=1)


class TensorBoard(Tracker):
    """Event files in RUN/tensorboard (or the saved folder): scalars, images; videos as a 4-frame strip."""

    name = "tensorboard"

    def __init__(self, run, label, config, state):
        super().__init__(run, label, config, state)
        from torch.utils.tensorboard import SummaryWriter

        fresh = "logdir" not in self.state
        self.state.setdefault("logdir", str(run / "tensorboard"))
        self.writer = SummaryWriter(self.state["logdir"])
        if fresh:
            self.writer.add_text("config", "```\n" + json.dumps(config, indent=1) + "\n```", 0)

    def log(self, values, step):
        for k, v in values.items():
            self.writer.add_scalar(k, v, step)
        self.writer.flush()

    def media(self, path, key, step):
        import numpy as np

        if path.suffix == ".png":
            from PIL import Image

            with Image.open(path) as im:
                img = np.asarray(im.convert("RGB"))
        else:
            img = _video_strip(path)
        self.writer.add_image(key, img, step, dataformats="HWC")
        self.writer.flush()

    def close(self):
        self.writer.close()


class WandB(Tracker):
    """A W&B run with the saved id (resume="allow"), its files under RUN/wandb; WANDB_MODE=offline works
    with no account, `wandb sync` uploads later."""

    name = "wandb"

    def __init__(self, run, label, config, state):
        super().__init__(run, label, config, state)
        import os
        import secrets

        import wandb

        self.state.setdefault("id", secrets.token_hex(4))  # W&B run ids: lowercase letters and digits
        self.state.setdefault("project", os.environ.get("WANDB_PROJECT", PROJECT))
        self.run = wandb.init(project=self.state["project"], name=label, id=self.state["id"], resume="allow",
                              dir=str(run), config=config)

    def log(self, values, step):
        self.run.log(values, step=step)

    def media(self, path, key, step):
        import wandb

        item = wandb.Image(str(path)) if path.suffix == ".png" else wandb.Video(str(path), format=path.suffix[1:])
        self.run.log({key: item}, step=step)

    def close(self):
        import wandb

        self.run.finish()
        # finish() only tells W&B's service process the run ended; the service closes the run's file on its
        # own time (seen empty right after finish under load, wandb 0.19). Tearing the service down waits
        # for it, so RUN/wandb is complete when the command returns; skipped if another run is live.
        if wandb.run is None:
            wandb.teardown()


class MLflow(Tracker):
    """An MLflow run (MLFLOW_TRACKING_URI, else MLflow's default), continued by its saved run id and
    tracking URI; media as artifacts."""

    name = "mlflow"

    def __init__(self, run, label, config, state):
        super().__init__(run, label, config, state)
        import os

        # bounded start-up against an unreachable server: MLflow's defaults retry 7 times with backoff
        # (about 4 minutes); here 2 retries of at most 10 s each, unless the user set them (docs/train.md)
        for key, value in (("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2"), ("MLFLOW_HTTP_REQUEST_TIMEOUT", "10"),
                           ("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")):
            os.environ.setdefault(key, value)
        import mlflow
        from mlflow.tracking import MlflowClient

        self.state.setdefault("tracking_uri", mlflow.get_tracking_uri())
        self.client = MlflowClient(self.state["tracking_uri"])
        if "run_id" not in self.state:
            name = os.environ.get("MLFLOW_EXPERIMENT_NAME", PROJECT)
            exp = self.client.get_experiment_by_name(name)
            exp_id = exp.experiment_id if exp is not None else self.client.create_experiment(name)
            self.state["run_id"] = self.client.create_run(exp_id, run_name=label).info.run_id
            from mlflow.entities import Param

            self.client.log_batch(self.state["run_id"], params=[Param(k, json.dumps(v)[:500]) for k, v in config.items()])
        else:
            self.client.update_run(self.state["run_id"], status="RUNNING")

    def log(self, values, step):
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        self.client.log_batch(self.state["run_id"], metrics=[Metric(k, v, now, step) for k, v in values.items()])

    def media(self, path, key, step):
        self.client.log_artifact(self.state["run_id"], str(path), artifact_path=key.rsplit("/", 1)[0])

    def close(self):
        self.client.set_terminated(self.state["run_id"])


KINDS = {cls.name: cls for cls in (TensorBoard, WandB, MLflow)}


class Trackers:
    """The run's trackers, used as a context manager; every call goes to each, and a tracker that fails is
    dropped with one warning on stderr (metrics.jsonl keeps every row either way)."""

    def __init__(self, run: Path, started: list[Tracker]):
        self.run, self.started = run, started

    def __bool__(self) -> bool:
        return bool(self.started)

    def _each(self, what: str, call) -> None:
        for t in list(self.started):
            try:
                call(t)
            except Exception as e:  # a tracker's fault must not end a run that metrics.jsonl records anyway
                self.started.remove(t)
                print(f"warning: tracker {t.name} failed to {what} ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                      f"it is off for the rest of this command, {self.run / 'metrics.jsonl'} has every row", file=sys.stderr)

    def log_row(self, row: dict) -> None:
        values = flatten(row)
        if values:
            self._each("log", lambda t: t.log(values, int(row.get("step", 0))))

    def log(self, values: dict[str, float], step: int) -> None:
        self._each("log", lambda t: t.log(values, step))

    def media(self, paths: list[Path], prefix: str, step: int) -> None:
        for p in paths:
            if Path(p).is_file():
                self._each("log media", lambda t, p=Path(p): t.media(p, f"{prefix}/{p.stem}", step))

    def close(self) -> None:
        self._each("close", lambda t: t.close())
        self.started = []

    def __enter__(self) -> "Trackers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def saved(run: Path) -> dict:
    """RUN/trackers.json: {"label": the trackers' run name, "trackers": {name: its state (ids)}}."""
    path = Path(run) / STATE_FILE
    return json.loads(path.read_text()) if path.is_file() else {"label": "", "trackers": {}}


def start(run: Path, names: list[str], label: str, config: dict) -> Trackers:
    """Start (or continue, from RUN/trackers.json) the named trackers and save their ids; a tracker that
    cannot start is a UserError naming it, and the ones already started are closed. A run keeps the
    label it was first given."""
    run = Path(run)
    doc = saved(run)
    label = doc["label"] or label
    states = doc["trackers"]
    started: list[Tracker] = []
    for name in check_names(names):
        try:
            started.append(KINDS[name](run, label, config, states.get(name, {})))
        except Exception as e:
            Trackers(run, started).close()
            first = str(e).splitlines()[0] if str(e) else ""
            raise UserError(f"--tracker {name} could not start ({type(e).__name__}: {first}); nothing was trained") from None
        states[name] = started[-1].state
    if started:
        atomic_write(run / STATE_FILE, json.dumps({"label": label, "trackers": states}, indent=1) + "\n")
    return Trackers(run, started)


def recorded(run: Path) -> list[str]:
    """The trackers this run's `fit` started."""
    return list(saved(run)["trackers"])


def follow(run: Path, enabled: bool = True) -> Trackers:
    """The trackers `fit` recorded for this run, continued (eval, rollout, render); none when disabled."""
    names = recorded(run) if enabled else []
    if not names:
        return Trackers(Path(run), [])
    meta = RunFolder(run).read_config()
    return start(run, names, Path(run).name, meta["config"])


def last_step(run: Path) -> int:
    """The run's last optimiser step: where eval's and render's values go on the trackers' axis."""
    return int(RunFolder(run).record("last").get("step", 0))
