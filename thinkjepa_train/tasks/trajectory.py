"""Trajectory: future 3-D joint positions (EgoDex, EgoExo4D hands) from the observed and predicted
latents; ADE, FDE and Acc in metres (docs/metrics.md), and A/F/Acc at each rollout horizon."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from thinkjepa_cache.datasets.egodex import FINGERS, JOINTS
from thinkjepa_cache.infra.errors import UserError

from ..models.heads import ReleaseTrajectoryHead, TrajectoryHead
from ..models.kinds import model_kind
from ..viz.drawing import PRED_COLOUR, TRUE_COLOUR, Canvas, error_line, frame_label, project
from ..viz.plots import pyplot, save_figure
from .base import Accumulator, Task, Window
from .metrics import TrajectorySums


def trajectory_array(cfg) -> str:
    """The trajectory target: each frame's camera frame (default, the paper's quantity) or the world frame."""
    return "targets/trajectory_camera" if cfg.traj_frame == "camera" else "targets/trajectory"


def trajectory_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """MSE over the valid (frame, joint) entries of [B, T, J, 3] trajectories."""
    w = valid.to(pred.dtype)[..., None]  # [B, T, J, 1]
    return ((pred.float() - target.float()) ** 2 * w).sum() / (w.sum() * 3).clamp(min=1.0)


class TrajectoryMetrics(Accumulator):
    """ADE/FDE/Acc streamed per batch; with keep, the predicted and true trajectories too."""

    def __init__(self, keep: bool):
        super().__init__(keep)
        self.sums = TrajectorySums()

    def add(self, batch: dict, out: dict) -> None:
        traj = (out["traj"].float(), batch["traj"], batch["traj_valid"])
        self.sums.add(*(t.cpu().numpy() for t in traj))
        if self.keep:
            self.hold(traj_hat=traj[0], traj=traj[1], traj_valid=traj[2])

    def result(self) -> dict[str, float]:
        return self.sums.result()

    def curves(self) -> dict[str, list]:
        return {"ade_per_frame": self.sums.ade_per_frame()}


class HorizonMetrics:
    """A@H, F@H, Acc@H: the trajectory metrics of the rollout's outputs cut to each horizon H (frames);
    each batch goes to the host once, then is cut per horizon."""

    def __init__(self, horizons: list[int]):
        self.sums = {h: TrajectorySums() for h in horizons}
        self.whole = TrajectorySums()  # every rolled-out frame: the per-frame curve

    def add(self, batch: dict, out: dict) -> None:
        paths = (out["traj"].float().cpu().numpy(), batch["traj"].cpu().numpy(), batch["traj_valid"].cpu().numpy())
        for h, sums in self.sums.items():
            sums.add(*(a[:, :h] for a in paths))
        self.whole.add(*(a[:, :max(self.sums)] for a in paths))

    def curves(self) -> dict[str, list]:
        return {"ade_per_frame": self.whole.ade_per_frame()}

    def result(self, h: int) -> dict[str, float]:
        if not self.sums[h].count:
            return {}
        m = self.sums[h].result()
        return {"A": m["ade"], "F": m["fde"], "Acc": m["acc"]}


class Trajectory(Task):
    name = "trajectory"
    help = "future 3-D joints (targets/trajectory_camera or targets/trajectory): ADE, FDE, Acc"
    selection = ("ade", False)
    columns = ("ade", "fde", "acc")
    metric_names = ("ade", "fde", "acc")
    horizon_metric_names = ("A", "F", "Acc")
    lower_is_better = ("ade", "fde", "A", "F")

    def arrays(self, cfg) -> list[str]:
        return [trajectory_array(cfg)]

    def explain_missing(self, store, cfg, missing):
        if missing == ["targets/trajectory_camera"] and store.has("targets/trajectory"):
            return (f"{store.location}: the store has world-frame trajectories only (built before camera-frame "
                    "targets); rebuild it for the paper's camera-frame metrics, or pass --traj-frame world")
        return None

    def load(self, store, cfg) -> dict:
        return {"has_valid": store.has("targets/trajectory_valid")}

    def item(self, ds, i: int, w: Window) -> dict[str, torch.Tensor]:
        traj = ds.row(trajectory_array(ds.data.cfg), i).numpy().astype(np.float32)  # [Tp+Tf frames, J, 3]
        valid = (ds.row("targets/trajectory_valid", i).numpy().astype(bool) if ds.data.task_data["has_valid"]
                 else np.isfinite(traj).all(-1))  # [frames, J]
        return {"traj_past": torch.from_numpy(traj[w.lo:w.boundary]),
                "traj": torch.nan_to_num(torch.from_numpy(traj[w.boundary:w.hi])),
                "traj_valid": torch.from_numpy(valid[w.boundary:w.hi])}

    def check_config(self, cfg) -> None:
        """Every head option applies here."""

    def head(self, cfg, layout, predicts: bool):
        if not model_kind(cfg).has_predictor:  # persistence copies the last observed position
            return None
        frames = layout.future_steps * layout.frames_per_step
        steps = layout.future_steps + (0 if cfg.head_input == "future" else layout.past_steps)
        if cfg.head == "release":  # v1 reads the predicted steps; v2 both, pooled in time by 2
            return ReleaseTrajectoryHead(layout.dim, steps, frames, layout.joints, pool=cfg.head_input == "all",
                                         dropout=cfg.dropout)
        return TrajectoryHead(layout.dim, steps, layout.patches, frames, layout.joints)

    def _head(self, model, ctx: torch.Tensor, predicted: torch.Tensor) -> torch.Tensor:
        """The head on the context [B, tp, P, D] and predicted [B, tf, P, D] latents, as the options say."""
        cfg = model.cfg
        predicted = predicted.detach() if cfg.head_detach else predicted
        return model.head(predicted if cfg.head_input == "future" else torch.cat([ctx, predicted], dim=1))

    def vlm_head_shape(self, layout) -> tuple[int, ...]:
        return (layout.future_steps * layout.frames_per_step, layout.joints, 3)

    def vlm_outputs(self, y):
        return {"traj": y}

    def _persist(self, batch: dict, frames: int) -> torch.Tensor:
        return batch["traj_past"][:, -1:].expand(-1, frames, -1, -1)  # [B, frames, J, 3]: the last observed

    def outputs(self, model, batch, past, future_hat):
        if model.head is None:
            return {"traj": self._persist(batch, model.layout.future_steps * model.layout.frames_per_step)}
        return {"traj": self._head(model, past, future_hat)}

    def block_outputs(self, model, batch, ctx, block):
        if model.head is None:
            return {"traj": self._persist(batch, block.shape[1] * model.layout.frames_per_step)}
        return {"traj": self._head(model, ctx, block)}

    def loss(self, out, batch, cfg, evaluating):
        if not (evaluating or out["traj"].requires_grad):  # a persistence copy: nothing to train
            return None
        return trajectory_loss(out["traj"], batch["traj"], batch["traj_valid"])

    def metrics(self, keep: bool) -> Accumulator:
        return TrajectoryMetrics(keep)

    def horizon_metrics(self, horizons: list[int]) -> HorizonMetrics:
        return HorizonMetrics(horizons)

    def sample_errors(self, arrays):
        sums = TrajectorySums()
        sums.add(arrays["traj_hat"], arrays["traj"], arrays["traj_valid"])
        return "ade", sums.per_sample_ade()

    def prediction_columns(self, arrays):
        n, t, j = arrays["traj_hat"].shape[:3]
        cols = {"trajectory": arrays["traj_hat"].reshape(n, -1).tolist(), "target": arrays["traj"].reshape(n, -1).tolist()}
        return cols, {b"trajectory_shape": f"{t},{j},3".encode()}

    def plots(self, run, split, arrays, metrics) -> None:
        trajectory_plot(run, split, arrays["traj_hat"], arrays["traj"])

    def render_arrays(self, store, cfg):
        if cfg.traj_frame != "camera":
            raise UserError("render projects camera-frame trajectories; this run predicts world-frame ones "
                            "(--traj-frame world): its paths are in trajectories-<split>.png")
        if not store.has("targets/intrinsics"):
            raise UserError(f"{store.location}: no targets/intrinsics, so the joints cannot be projected onto the "
                            "frames (EgoDex stores have them)")
        return ["targets/intrinsics"]

    def render(self, sample, width):
        """Every frame with the true joints (green) projected with the stored intrinsics in that frame's
        camera frame; future frames also with the predicted joints (magenta) and their mean error."""
        k = sample.targets["targets/intrinsics"]
        true = np.concatenate([sample.batch["traj_past"], sample.batch["traj"]])  # [T, J, 3], camera frame
        valid = np.concatenate([np.isfinite(sample.batch["traj_past"]).all(-1), sample.batch["traj_valid"].astype(bool)])
        pred = sample.out["traj"]  # [Tf, J, 3]
        uv_true, front_true = project(true, k, sample.camera)
        uv_pred, front_pred = project(pred, k, sample.camera)
        edges = hand_edges(list(JOINTS)) if true.shape[1] == len(JOINTS) else []
        canvas = Canvas(sample.frames.shape[1:3], width, caption_lines=4)
        frames = []
        for t, img in enumerate(sample.frames):
            bones = []
            line = "true joints (green)"
            if t >= sample.observed:
                f = t - sample.observed
                ok = valid[t]
                err = np.linalg.norm(pred[f] - true[t], axis=-1)[ok]
                bones.append((uv_pred[f], front_pred[f], edges, PRED_COLOUR))
                line = (f"mean joint error {100 * err.mean():.1f} cm ({int(ok.sum())} joints)" if ok.any()
                        else "no valid joint in this frame")
            bones.append((uv_true[t], front_true[t] & valid[t], edges, TRUE_COLOUR))
            frames.append(canvas.draw([img], [frame_label(sample, t), line, "green true, magenta predicted",
                                              error_line(sample)], skeletons=bones))
        return frames


def hand_edges(names: list[str]) -> list[tuple[int, int]]:
    """Bones between named hand joints (EgoDex's names): each finger's chain, the hand to each finger's
    first joint, the forearm to the hand."""
    at = {n: k for k, n in enumerate(names)}
    edges = []
    for side in ("right", "left"):
        hand, fore = at.get(f"{side}Hand"), at.get(f"{side}Forearm")
        if hand is not None and fore is not None:
            edges.append((fore, hand))
        for finger in (*FINGERS, "Thumb"):
            chain = [at[n] for n in names if n.startswith(f"{side}{finger}")]
            edges += list(zip(chain, chain[1:]))
            if chain and hand is not None:
                edges.append((hand, chain[0]))
    return edges


def trajectory_plot(run: Path, split: str, pred: np.ndarray, gt: np.ndarray, joints=(25, 51)) -> Path:
    """x-z paths of a few joints of the first samples: true solid, predicted dashed."""
    plt = pyplot()
    n = min(3, len(pred))
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 3.5), squeeze=False)
    for s in range(n):
        ax = axes[0, s]
        for j in [j for j in joints if j < gt.shape[2]] or [0]:
            line, = ax.plot(gt[s, :, j, 0], gt[s, :, j, 2], label=f"joint {j}")
            ax.plot(pred[s, :, j, 0], pred[s, :, j, 2], "--", color=line.get_color())
        ax.set_xlabel("x (m)"), ax.set_ylabel("z (m)"), ax.set_title(f"sample {s}")
    axes[0, 0].legend()
    fig.tight_layout()
    path = run / f"trajectories-{split}.png"
    save_figure(fig, path)
    return path
