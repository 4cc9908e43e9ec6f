"""Rollout: the latents themselves are the target (BAIR's action-conditioned video prediction). Trained
teacher-forced block by block, evaluated by recursive rollout over every stored future step (paper
Eqs. 3-4); its metrics are the latent distances FD, SL1 and CD."""

from __future__ import annotations

import numpy as np
import torch

from thinkjepa_cache.infra.errors import UserError

from ..viz.drawing import Canvas, error_line, frame_label, pca_rgb
from .base import Task, Window


class Rollout(Task):
    name = "rollout"
    help = "the future latents block by block, action-conditioned (targets/actions): FD, SL1, CD"
    selection = ("fd", False)
    columns = ("fd", "sl1", "cd")
    metric_names = ("fd", "sl1", "cd")
    lower_is_better = ("fd", "sl1", "cd")
    latent_prefix = ""
    blockwise = True
    finite_arrays = ("targets/actions",)  # the predictor reads them

    def arrays(self, cfg) -> list[str]:
        return ["targets/actions"]

    def future_steps(self, cfg, past: int, stored: int) -> int:
        return past  # blocks as long as the context

    def check_future_steps(self, steps: int, stored: int) -> None:
        if stored % steps:
            raise UserError(f"--future-steps {steps}: rollout blocks must divide the store's {stored} future steps")

    def layout_fields(self, header) -> dict[str, int]:
        return {"action_dim": header.dims.targets["actions"].shape[-1] * header.frames_per_step}  # per latent step

    def item(self, ds, i: int, w: Window) -> dict[str, torch.Tensor]:
        act = ds.row("targets/actions", i).numpy().astype(np.float32)[w.lo:w.hi]  # [frames, A]
        return {"actions": torch.from_numpy(act.reshape(w.past_steps + w.future_steps, -1))}  # [steps, f*A]

    def vlm_head_shape(self, layout) -> tuple[int, ...]:
        raise UserError("--model vlm-mlp predicts no latents, so it cannot roll out; use --model vlm-only")

    def prediction_columns(self, arrays):
        return {"latent_fd": arrays["latent_fd"].tolist()}, {}  # per sample: FD averaged over its tokens

    def render(self, sample, width):
        """The true frame beside the true and the predicted latents of its step, as PCA-to-RGB images
        (one PCA fitted on this sample's true latents); observed steps have no prediction (grey)."""
        past, future, hat = sample.batch["past"], sample.batch["future"], sample.out["future_hat"]  # [S, P, D]
        true_rgb, pred_rgb = pca_rgb(np.concatenate([past, future]), hat, sample.grid)
        tp, f = len(past), sample.frames_per_step
        block = sample.block_steps
        grey = np.full_like(true_rgb[0], 0.5)
        canvas = Canvas(sample.frames.shape[1:3], width, panels=3, caption_lines=3)
        frames = []
        for t, img in enumerate(sample.frames):
            step = t // f
            if step < tp:
                pred, info = grey, "observed step: no prediction"
            else:
                k = step - tp
                fd = float(np.linalg.norm(hat[k] - future[k], axis=-1).mean())
                pred, info = pred_rgb[k], f"block {k // block + 1}, step {k + 1}: latent FD {fd:.3f}"
            frames.append(canvas.draw([img, true_rgb[step], pred], [
                frame_label(sample, t), "panels: frame | true latent (PCA) | predicted latent (same PCA)",
                f"{info}  {error_line(sample)}"]))
        return frames
