"""`render`: what a trained run predicts, drawn on the sample's own frames (read back from the source
video through the store's recorded frame numbers), one mp4 and one GIF per sample (`Run.render`).

Each task draws its own frames (`Task.render`, with drawing.py's helpers): trajectories project the true
and predicted joints with the stored intrinsics, contact writes the label, the predicted probability
and the VLM's text, rollout puts a PCA-to-RGB view of the true and predicted latents beside the frame.
`--worst`/`--best` rank a split by the task's per-sample error (`Task.sample_errors`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from thinkjepa_cache.datasets.source_frames import SourceFrames
from thinkjepa_cache.formats.video import write_mp4
from thinkjepa_cache.infra.errors import SampleError, UserError
from thinkjepa_cache.infra.jsonio import write_json
from thinkjepa_cache.store import Store

from ..training.evaluate import eval_batches, evaluate
from ..viz.drawing import RenderSample, safe_name, write_gif

if TYPE_CHECKING:
    from .trained import Run


# ---- choosing and reading samples -------------------------------------------------------------------
def choose(run: "Run", split: str, samples: list[int] | None, worst: int | None, best: int | None):
    """(store indices, {index: (metric, error)}): the given samples, or the split's worst/best N by the
    task's per-sample error."""
    model, data, cfg, dev = run.model, run.data, run.config, run.device
    if samples is not None:
        idx = data.chosen(samples)
        arrays = evaluate(model, data, split, dev, cfg, keep=True, indices=idx).arrays
    else:
        arrays = evaluate(model, data, split, dev, cfg, keep=True).arrays
    try:
        name, err = data.task.sample_errors(arrays)
    except UserError:
        if samples is None:
            raise
        return [int(i) for i in idx], {}
    errors = {int(i): (name, float(e)) for i, e in zip(arrays["index"], err)}
    if samples is not None:
        return [int(i) for i in idx], errors
    key = np.nan_to_num(err, nan=np.inf) if best else -np.nan_to_num(err, nan=-np.inf)  # NaN (undefined) last
    order = np.argsort(key, kind="stable")
    n = best or worst
    return [int(arrays["index"][k]) for k in order[:n]], errors


def read_samples(run: "Run", indices: list[int], frames: SourceFrames, errors: dict, camera: str):
    """One RenderSample per index: the model run on its item, its window's frames from the source."""
    model, data, cfg, dev = run.model, run.data, run.config, run.device
    task, lay = data.task, data.layout
    ds = data.dataset("all", full_future=task.blockwise, indices=np.asarray(indices))
    blocks = lay.stored_future_steps // lay.future_steps if task.blockwise else None
    f, lo = lay.frames_per_step, data.tp_all - lay.past_steps
    hi = lo + lay.past_steps + ds.future_steps
    store = frames.store
    shard = store.shard_samples
    extra = task.render_arrays(store, cfg)
    for batch, out in eval_batches(model, ds, cfg, dev, blocks):
        batch = {k: v.float().cpu().numpy() if v.is_floating_point() else v.cpu().numpy() for k, v in batch.items()}
        out = {k: v.float().cpu().numpy() for k, v in out.items() if hasattr(v, "cpu")}
        for b, i in enumerate(batch["index"].tolist()):
            numbers = frames.dense_numbers(i)[lo * f:hi * f]
            try:
                pixels = frames.read(i, numbers)
            except SampleError as e:
                raise UserError(f"sample {i}: {e}") from None
            text = str(store.strings("text", shards=[i // shard])[i])
            yield RenderSample(i, str(frames.sample_id[i]), pixels, numbers, lay.past_steps * f, f, lay.future_steps,
                               np.asarray(store.read("frames/vlm", i), np.int64), text,
                               {k: v[b] for k, v in batch.items()}, {k: v[b] for k, v in out.items()},
                               errors.get(i), lay.grid, {name: np.asarray(store.read(name, i)) for name in extra}, camera)


def render_run(run: "Run", split: str, samples: list[int] | None, worst: int | None, best: int | None, out: Path,
               root, manifest, width: int, fps: float | None, gif: bool, camera: str, echo=print) -> list[dict]:
    """Render the chosen samples of a run into `out` (mp4 + GIF each, and render.json, the index)."""
    frames = SourceFrames(Store.open(run.data.path), root, manifest)
    indices, errors = choose(run, split, samples, worst, best)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for rank, s in enumerate(read_samples(run, indices, frames, errors, camera)):
        images = run.task.render(s, width)
        rate = fps or float(frames.store.read("meta/fps", s.index)) or 10.0
        stem = out / f"{rank:02d}-{safe_name(s.sample_id)}"
        write_mp4(stem.with_suffix(".mp4"), np.stack(images), max(1, int(round(rate))))
        if gif:
            write_gif(stem.with_suffix(".gif"), images, rate)
        entry = {"rank": rank, "index": s.index, "sample_id": s.sample_id, "frames": len(images),
                 "source_frames": s.numbers.tolist(), "observed": s.observed,
                 "mp4": stem.with_suffix(".mp4").name, **({"gif": stem.with_suffix(".gif").name} if gif else {}),
                 **({"metric": s.error[0], "error": s.error[1]} if s.error else {})}
        written.append(entry)
        echo(f"wrote {stem.with_suffix('.mp4')} ({len(images)} frames" + (f", {s.error[0]} {s.error[1]:.4f})" if s.error else ")"))
    write_json(out / "render.json", {"run": str(run.path), "split": split, "checkpoint": run.checkpoint,
                                     "selection": "samples" if samples is not None else ("best" if best else "worst"),
                                     "samples": written})
    return written
