"""Video I/O with PyAV (it bundles FFmpeg): decode only the frames a sample needs, write test/sim mp4s.

Frame index k means the k-th decoded frame in presentation order; a variable-frame-rate video is
indexed the same way and its timestamps are reported in errors, not used for sampling.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import av
import numpy as np

from ..infra.errors import SampleError


@contextmanager
def _video(path: str | os.PathLike, failure: Callable[[Exception], str]):
    """(container, first video stream) of `path`; a missing file, no video stream or an FFmpeg error
    becomes a SampleError naming the file (`failure` words the last one)."""
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise SampleError(f"{path}: no video stream")
            yield c, c.streams.video[0]
    except SampleError:
        raise
    except FileNotFoundError:
        raise SampleError(f"{path}: file not found") from None
    except (av.error.FFmpegError, ValueError, OSError) as e:
        raise SampleError(f"{path}: {failure(e)}") from None


def probe(path: str | os.PathLike) -> tuple[int, float, int, int]:
    """(num_frames, fps, height, width) without decoding; counts packets when the header has no count."""
    with _video(path, lambda e: f"cannot open video ({type(e).__name__}: {e})") as (c, s):
        fps = float(s.average_rate or s.guessed_rate or 0.0)
        n = s.frames
        if n <= 0:
            n = sum(1 for p in c.demux(s) if p.size)
        return int(n), fps, int(s.codec_context.height), int(s.codec_context.width)


def read_frames(path: str | os.PathLike, indices: np.ndarray) -> np.ndarray:
    """RGB frames at the given (sorted or not) indices -> [len(indices), H, W, 3] uint8.

    Decodes sequentially and stops after the last needed frame. A decode error or a video shorter
    than the last index is a SampleError naming the file, frame and timestamp.
    """
    indices = np.asarray(indices, dtype=np.int64)
    wanted = sorted(set(indices.tolist()))
    last = wanted[-1]
    got: dict[int, np.ndarray] = {}
    k, t = -1, 0.0

    def failure(e: Exception) -> str:  # names the last frame decoded and its timestamp
        return f"decode error after frame {k} (t={t:.3f}s): {type(e).__name__}: {e}"

    with _video(path, failure) as (c, s):
        for k, frame in enumerate(c.decode(s)):
            t = float(frame.time or 0.0)
            if k in wanted:
                got[k] = frame.to_ndarray(format="rgb24")
            if k >= last:
                break
    if last not in got:
        raise SampleError(f"{path}: video ends at frame {k} (t={t:.3f}s) but the sampling needs frame {last}")
    shapes = {got[i].shape for i in wanted}
    if len(shapes) != 1:
        raise SampleError(f"{path}: frame size changes within the video ({sorted(shapes)})")
    return np.stack([got[i] for i in indices.tolist()])


def read_at_times(path: str | os.PathLike, times: np.ndarray, tolerance: float) -> np.ndarray:
    """RGB frames [len(times), H, W, 3] uint8 whose timestamps are within `tolerance` seconds of `times`
    (a LeRobot video holds several episodes, addressed by time). Seeks to the first wanted time, decodes
    on until the last; a time no frame matches is a SampleError naming the file and the time."""
    times = np.asarray(times, dtype=np.float64)
    lo, hi = float(times.min()), float(times.max())
    got: dict[int, np.ndarray] = {}
    t = 0.0

    def failure(e: Exception) -> str:
        return f"decode error near t={t:.3f}s: {type(e).__name__}: {e}"

    with _video(path, failure) as (c, s):
        if lo > tolerance and s.time_base is not None:
            c.seek(int((lo - tolerance) / s.time_base), stream=s, backward=True, any_frame=False)
        for frame in c.decode(s):
            t = float(frame.time or 0.0)
            if t > hi + tolerance:
                break
            near = np.flatnonzero(np.abs(times - t) <= tolerance)
            if near.size:
                img = frame.to_ndarray(format="rgb24")
                for j in near.tolist():
                    got.setdefault(j, img)
    missing = [j for j in range(len(times)) if j not in got]
    if missing:
        raise SampleError(f"{path}: no frame within {tolerance:.4f}s of t={times[missing[0]]:.4f}s "
                          f"(the episode's timestamps do not match its video; last frame decoded at t={t:.4f}s)")
    return np.stack([got[j] for j in range(len(times))])


def rgb_to_yuv420p(img: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 RGB -> [H*3/2, W] planar yuv420p (BT.601, limited range, 2x2 chroma mean).

    Done here rather than by FFmpeg's swscale, whose cached converter carries state from one video to
    the next and made the same frames encode differently within one process.
    """
    x = img.astype(np.float32)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    y = 16 + (65.481 * r + 128.553 * g + 24.966 * b) / 255
    cb = 128 + (-37.797 * r - 74.203 * g + 112.0 * b) / 255
    cr = 128 + (112.0 * r - 93.786 * g - 18.214 * b) / 255
    h, w = y.shape
    sub = lambda c: c.reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))  # noqa: E731
    planes = [y, sub(cb).reshape(h // 4, w), sub(cr).reshape(h // 4, w)]
    return np.clip(np.rint(np.concatenate(planes, axis=0)), 0, 255).astype(np.uint8)


def as_stored(frames: np.ndarray) -> np.ndarray:
    """[T, H, W, 3] uint8 frames as a lossless yuv420p video of them (write_mp4(lossless=True), what `collect`
    writes) decodes them: the chroma subsampled, converted back by FFmpeg as decoding does; no file."""
    return np.stack([av.VideoFrame.from_ndarray(rgb_to_yuv420p(img), format="yuv420p").to_ndarray(format="rgb24")
                     for img in frames])


def write_mp4(path: str | os.PathLike, frames: np.ndarray, fps: int, crf: int = 18, lossless: bool = False) -> None:
    """Write [T, H, W, 3] uint8 frames as h264 yuv420p, one thread, bit-exact flags. The decoded frames of a
    rerun are identical with `lossless`; the mp4 bytes can still differ between processes (docs/simulate.md).

    lossless: qp 0 with no B-frames, so each decoded frame depends on that frame alone (tests use it).
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    t, h, w, _ = frames.shape
    if h % 4 or w % 2:
        raise ValueError(f"frame size {w}x{h}: width must be even and height a multiple of 4 for yuv420p")
    with av.open(str(tmp), "w", format="mp4", options={"fflags": "+bitexact"}) as c:
        opts = {"qp": "0", "bf": "0"} if lossless else {"crf": str(crf)}
        s = c.add_stream("libx264", rate=fps, options={**opts, "threads": "1", "preset": "medium"})
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.codec_context.thread_count = 1  # x264 output depends on its thread count; fix it
        s.codec_context.thread_type = "NONE"
        s.codec_context.flags |= av.codec.context.Flags.bitexact
        for img in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(rgb_to_yuv420p(img), format="yuv420p")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    os.replace(tmp, path)
