"""Stage one on new clips for a trained run (`thinkjepa-train predict --videos`): a store of those clips
built in-process with the protocol and models that built the run's store, so predicting from it is
predicting from a store of those clips (the same code path, tested equal)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from ..datasets.manifest import validate_rows
from ..encoders.resolve import check_available, resolve_models
from ..infra.errors import UserError
from ..store import StoreHeader


def video_rows(paths: list[Path]) -> tuple[Path, list[dict]]:
    """(root, manifest rows) for a folder (every clip under it, its labels table if any) or a list of
    clip files (their common folder is the root)."""
    from ..datasets.videos import VIDEO_SUFFIXES, VideosAdapter  # lazy: brings av

    paths = [Path(p).resolve() for p in paths]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise UserError(f"--videos: no such file or folder: {missing[0]}")
    if len(paths) == 1 and paths[0].is_dir():
        root = paths[0]
        rows = VideosAdapter().walk(root)
    else:
        bad = [str(p) for p in paths if p.is_dir() or p.suffix.lower() not in VIDEO_SUFFIXES]
        if bad:
            raise UserError(f"--videos: give one folder or video files ({', '.join(VIDEO_SUFFIXES)}); not a video: {bad[0]}")
        import os

        root = Path(os.path.commonpath([str(p.parent) for p in paths]))
        wanted = {p.relative_to(root).as_posix() for p in paths}
        rows = [r for r in VideosAdapter().walk(root) if r["video"] in wanted]
    return root, [{**r, "split": "test"} for r in rows]


def videos_pipeline(header: StoreHeader):
    """The pipeline that built `header`'s store, reading clips with the videos adapter instead."""
    pipe = header.pipeline
    if pipe is None:
        raise UserError("--videos: the run's store records no pipeline (a synthetic store); build one with "
                        "`thinkjepa-cache build` to predict from videos")
    return replace(pipe, dataset=replace(pipe.dataset, name="videos", adapter="videos", targets=[], unlabelled=True,
                                         simulate_if_missing=False))


def recorded_models(header: StoreHeader, models: str | None, device: str, command: str = "--videos"):
    """The frozen encoders that built `header`'s store, loaded once (models paper | tiny | DIR); other
    weights than the recorded ones are one line, starting with `command` (what asked for them)."""
    import torch

    from .builder import Models, pick_dtype  # lazy: brings av, torch
    from ..infra.devices import pick_device  # lazy: brings torch

    pipe = videos_pipeline(header)
    choice = resolve_models(pipe, models)
    check_available(choice)
    dev = pick_device(device)
    recorded = header.models
    dtype = getattr(torch, recorded.get("compute_dtype", "")) if recorded.get("compute_dtype") else pick_dtype("auto", dev)
    loaded = Models(choice, pipe, dev, dtype)
    now = loaded.identity()
    for role in ("vjepa", "vlm"):
        if now[role] != recorded.get(role):
            raise UserError(f"{command}: the run's store was built with {role} {recorded.get(role)}, --models gives "
                            f"{now[role]}; pass the models that built it (--models paper, tiny or DIR)")
    return loaded


def build_videos_store(header: StoreHeader, paths: list[Path], models, device: str, out: Path,
                       decode_workers: int = 0) -> tuple[str, int, dict[int, str]]:
    """Build `out` from the clips with `header`'s recorded pipeline (its sampling, models section,
    layers, prompt) and models (a name, or Models already loaded by `recorded_models`); returns
    (store, samples committed, failures)."""
    from .builder import Models, run_build  # lazy: brings av, torch

    pipe = videos_pipeline(header)
    loaded = models if isinstance(models, Models) else recorded_models(header, models, device)
    root, rows = video_rows(paths)
    rows = validate_rows(rows, str(root), root)
    res = run_build(pipe, rows, root, str(out), loaded, decode_workers=decode_workers)
    return str(out), res.committed, res.failed
