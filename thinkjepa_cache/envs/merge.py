"""Episodes recorded by `collect` or `plan --record`, kept as collections, and joined into one dataset
(`thinkjepa-cache merge`): the data-aggregation step of DAgger-style rounds, where a planner's own
episodes are added to the data its model was trained on (docs/datasets.md, "Joining collections").

A collection is a folder holding a LeRobot dataset, its `collect.json` (the env it was recorded in, and
how) and each episode staged under `.episodes/` (collect.py, recording.py); merging reads the staged episodes, so the
dataset it writes is made exactly as `collect` makes one, and is itself a collection that can be merged.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from ..formats.lerobot_writer import COLLECTION_FILE, STAGING, Episode, recorded_env, staged_file, write_dataset
from ..infra.errors import UserError
from ..infra.jsonio import atomic_path, atomic_write
from .recording import check_new


def staged(root: Path) -> list[Path]:
    """The staged episode files of the collection at `root`, in episode order (as collect reads them back);
    one line if it is not one, or not finished."""
    root = Path(root)
    if not (root / COLLECTION_FILE).is_file():
        raise UserError(f"{root}: not a collection (no {COLLECTION_FILE}); merge joins what collect or plan --record wrote")
    try:
        want = int(json.loads((root / COLLECTION_FILE).read_text())["episodes"])
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"{root / COLLECTION_FILE}: not the file collect or plan --record writes "
                        f"({type(e).__name__}: {e}); merge reads its episode count") from None
    files = [staged_file(root, e) for e in range(want)]
    have = sum(f.is_file() for f in files)
    if have < want or not (root / "meta" / "info.json").is_file():
        raise UserError(f"{root}: an unfinished collection ({have} of {want} episodes staged); finish it "
                        "(rerun its collect) before merging it")
    return files


def fps_of(root: Path) -> int:
    return int(json.loads((Path(root) / "meta" / "info.json").read_text())["fps"])


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)  # the staged file is written once and never changed: a hard link is a copy
    except OSError:  # another file system: a copy, by rename like every other write
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)


def merge(out: Path, sources: list[Path]) -> dict:
    """One dataset at `out` holding the episodes of `sources` in order (each source's in its own order).
    They must have been recorded in the same env (id and kwargs), at the same fps, with frames, actions and
    states of the same shapes; anything else is one line naming the first source that differs."""
    if len(sources) < 2:
        raise UserError("merge joins two collections or more: give them after --out")
    out = Path(out)
    check_new(out)
    sources = [Path(s) for s in sources]
    if any(s.resolve() == out.resolve() for s in sources):
        raise UserError(f"--out {out} is one of the sources; give a new folder")
    files = [staged(s) for s in sources]
    episodes = [[Episode.load(f) for f in fs] for fs in files]  # [source][episode], each file read once
    kinds = [(recorded_env(s), fps_of(s), _shapes(eps[0])) for s, eps in zip(sources, episodes)]
    (env, fps, shape) = kinds[0]
    for s, (s_env, s_fps, s_shape) in zip(sources[1:], kinds[1:]):
        if s_env != env:
            raise UserError(f"{s}: recorded in {s_env}, {sources[0]} in {env}; merge joins episodes of one env")
        if s_fps != fps:
            raise UserError(f"{s}: {s_fps} fps, {sources[0]} {fps}; merge joins episodes of one frame rate")
        if s_shape != shape:
            raise UserError(f"{s}: frames, actions and states of shapes {s_shape}, {sources[0]}'s {shape}; "
                            "merge joins episodes of one env")
    (out / STAGING).mkdir(parents=True)
    order = [f for fs in files for f in fs]
    for e, f in enumerate(order):
        _link(f, staged_file(out, e))
    episodes = [ep for eps in episodes for ep in eps]
    write_dataset(out, episodes, fps=fps)
    atomic_write(out / COLLECTION_FILE, json.dumps({**env, "policy": "merge", "episodes": len(order),
                                                   "merged": [{"from": str(s), "episodes": len(fs)}
                                                              for s, fs in zip(sources, files)]}, indent=2))
    return {"episodes": len(order), "frames": sum(len(ep.frames) for ep in episodes)}


def _shapes(ep: Episode) -> tuple:
    return ep.frames.shape[1:], ep.action.shape[1:], None if ep.state is None else ep.state.shape[1:]
