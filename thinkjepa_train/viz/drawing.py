"""Drawing frames: what one sample to draw holds (`RenderSample`), projecting 3D points into a frame,
PCA-to-RGB latents, a matplotlib canvas that returns pixels, captions, GIFs. It knows pixels and frames,
not tasks or runs: each task draws its own frames with these (`Task.render`), and `render` (render.py)
picks the samples and writes the files."""

from __future__ import annotations

import re
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from thinkjepa_cache.infra.errors import UserError

TRUE_COLOUR = (0.0, 1.0, 0.0)  # the true skeleton, drawn last (on top)
PRED_COLOUR = (1.0, 0.0, 1.0)  # the predicted skeleton
CAPTION_LINE_PX = 14


@dataclass
class RenderSample:
    """One sample to draw: its window's frames and what the model said about them (numpy, per sample)."""

    index: int  # store index
    sample_id: str
    frames: np.ndarray  # [T, H, W, 3] uint8, the window's dense frames: observed, then future
    numbers: np.ndarray  # [T] their source frame numbers
    observed: int  # the first `observed` frames are the context
    frames_per_step: int
    block_steps: int  # latent steps per predicted block
    vlm_frames: np.ndarray  # the source frame numbers the VLM saw
    text: str  # the VLM's generated text
    batch: dict[str, np.ndarray]  # the item's fields (targets, latents)
    out: dict[str, np.ndarray]  # the model's outputs
    error: tuple[str, float] | None  # the ranking metric and this sample's value
    grid: tuple[int, int]  # V-JEPA patch grid (rows, cols)
    targets: dict[str, np.ndarray] = field(default_factory=dict)  # the store's per-sample targets the task asks for
    camera: str = "arkit"


# ---- geometry ------------------------------------------------------------------------------------
def project(points: np.ndarray, intrinsics: np.ndarray, convention: str = "arkit") -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points [..., 3] -> pixel coordinates [..., 2] and a mask of points in front of the
    camera. arkit (EgoDex): x right, y up, looking down -z; opencv: x right, y down, looking down +z."""
    p = np.asarray(points, np.float64)
    if convention == "arkit":
        p = p * np.array([1.0, -1.0, -1.0])  # to x right, y down, z forward
    elif convention != "opencv":
        raise UserError(f"--camera must be arkit or opencv, got {convention!r}")
    front = p[..., 2] > 1e-6
    uvw = p @ np.asarray(intrinsics, np.float64).T  # [..., 3]
    z = np.where(front, uvw[..., 2], 1.0)
    return uvw[..., :2] / z[..., None], front


def pca_rgb(true: np.ndarray, pred: np.ndarray | None, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray | None]:
    """Latents [S, P, D] -> RGB images [S, rows, cols, 3] in [0, 1]: three principal components fitted on
    the true latents (all their tokens), scaled by the true projections' 1st-99th percentiles; the
    predicted latents go through the same map, so a colour means the same direction in both."""
    s, p, d = true.shape
    x = true.reshape(-1, d).astype(np.float64)  # [S*P, D]
    mean = x.mean(0)
    _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
    basis = vt[:3].T  # [D, 3]
    proj = (x - mean) @ basis
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)

    def to_rgb(z: np.ndarray) -> np.ndarray:
        y = ((z.reshape(-1, d) - mean) @ basis - lo) / np.maximum(hi - lo, 1e-12)
        return np.clip(y, 0, 1).reshape(len(z), *grid, 3)  # [S, rows, cols, 3]

    return to_rgb(true), None if pred is None else to_rgb(pred)


# ---- drawing --------------------------------------------------------------------------------------
class Canvas:
    """Draws one output frame: panels side by side (the source frame first, scaled to `width`), points
    and bones in source-pixel coordinates on the first panel, and a caption band below. One matplotlib
    figure reused for every frame; `draw()` returns [H, W, 3] uint8 with H a multiple of 4, W even."""

    def __init__(self, frame_hw: tuple[int, int], width: int, panels: int = 1, caption_lines: int = 3):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        h, w = frame_hw
        self.src_hw = (h, w)
        self.ph = max(4, int(round(h * width / w / 4)) * 4)
        self.pw = width
        cap = CAPTION_LINE_PX * caption_lines + 6
        self.height = self.ph + cap + (-(self.ph + cap)) % 4
        self.width = self.pw * panels
        self.fig = Figure(figsize=(self.width / 100, self.height / 100), dpi=100)
        self.agg = FigureCanvasAgg(self.fig)
        top = 1 - self.ph / self.height
        self.axes = [self.fig.add_axes((k / panels, top, 1 / panels, self.ph / self.height)) for k in range(panels)]
        self.caption = self.fig.add_axes((0, 0, 1, top))
        self.fontsize = max(5.0, min(8.0, self.width / 60))
        self.chars = int(self.width / (0.6 * self.fontsize * 100 / 72))  # monospace characters per caption line

    def draw(self, images: list[np.ndarray], caption: list[str], skeletons=()) -> np.ndarray:
        """images: per panel [h, w, 3] (uint8 or float in [0, 1]); skeletons: (uv [J, 2] source pixels, visible
        [J], edges, colour) on panel 0, drawn in order; caption: lines under the panels."""
        h, w = self.src_hw
        for k, ax in enumerate(self.axes):
            ax.clear()
            ax.set_axis_off()
            if k < len(images):
                ax.imshow(images[k], extent=(-0.5, w - 0.5, h - 0.5, -0.5), interpolation="nearest", aspect="auto")
            ax.set_xlim(-0.5, w - 0.5), ax.set_ylim(h - 0.5, -0.5)
        ax = self.axes[0]
        for uv, visible, edges, colour in skeletons:
            for a, b in edges:
                if visible[a] and visible[b]:
                    ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=colour, linewidth=1.2)
            ax.scatter(uv[visible, 0], uv[visible, 1], s=16, color=colour, edgecolors="none", zorder=3)
        self.caption.clear()
        self.caption.set_axis_off()
        self.caption.set_facecolor("black")
        self.caption.add_patch(_rect(self.caption))
        for k, line in enumerate(caption):
            self.caption.text(0.005, 1 - (k + 0.8) * CAPTION_LINE_PX / (self.height - self.ph), line[:self.chars],
                              color="white", fontsize=self.fontsize, family="monospace", transform=self.caption.transAxes,
                              va="center")
        self.agg.draw()
        return np.asarray(self.agg.buffer_rgba())[..., :3].copy()


def _rect(ax):
    from matplotlib.patches import Rectangle

    return Rectangle((0, 0), 1, 1, transform=ax.transAxes, color="black")


def wrap(text: str, width: int, lines: int) -> list[str]:
    out = textwrap.wrap(" ".join(text.split()), width) or [""]
    return out[:lines - 1] + ([out[lines - 1] + (" ..." if len(out) > lines else "")] if len(out) >= lines else [])


def frame_label(s: RenderSample, t: int) -> str:
    role = "observed" if t < s.observed else f"future +{t - s.observed + 1}"
    seen = ", VLM saw it" if s.numbers[t] in set(s.vlm_frames.tolist()) else ""
    return f"frame {int(s.numbers[t])} ({role}{seen})  {s.sample_id}"


def error_line(s: RenderSample) -> str:
    return f"sample {s.error[0]} {s.error[1]:.4f}" if s.error else ""


def plain_frames(s: RenderSample, width: int) -> list[np.ndarray]:
    """Frames with their role and number, and the latent FD of the step each future frame belongs to:
    a task without a drawing of its own."""
    canvas = Canvas(s.frames.shape[1:3], width, caption_lines=2)
    fd = None
    if "future_hat" in s.out:
        fd = np.linalg.norm(s.out["future_hat"] - s.batch["future"], axis=-1).mean(-1)  # [steps]
    out = []
    for t in range(len(s.frames)):
        step = (t - s.observed) // s.frames_per_step
        extra = f"latent FD of this step {fd[step]:.3f}" if fd is not None and t >= s.observed and step < len(fd) else ""
        out.append(canvas.draw([s.frames[t]], [frame_label(s, t), "  ".join(x for x in (extra, error_line(s)) if x)]))
    return out


# ---- media ----------------------------------------------------------------------------------------
def write_gif(path: Path, frames: list[np.ndarray], fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f).convert("P", palette=Image.Palette.ADAPTIVE, colors=128) for f in frames]
    tmp = path.with_name(path.name + ".part")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    tmp.replace(path)


def safe_name(sample_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", sample_id).strip("_") or "sample"
