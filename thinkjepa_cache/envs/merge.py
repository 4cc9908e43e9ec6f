"""Episodes recorded by `collect` or `plan --record`, kept as collections, and joined into one dataset
(`thinkjepa-cache merge`): the data-aggregation step of DAgger-style rounds, where a planner's own
episodes are added to the data its model was trained on (docs/datasets.md, "Joining collections").

A collection is a folder holding a LeRobot dataset, its `collect.json` (the env it was recorded in, and
how) and each episode staged under `.episodes/` (collect.py); merging reads the staged episodes, so the
dataset it writes is made exactly as `collect` makes one, and is itself a collection that can be merged.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from ..formats.lerobot_writer import COLLECTION_FILE, STAGING, Episode, recorded_env, write_dataset
from ..infra.errors import UserError
from ..infra.jsonio import atomic_write


def check_new(out: Path, flag: str = "--out") -> None:
    """`out` is a new or empty folder: a collection is never written over another's files."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{flag} {out}: not a new or empty folder; give a new one")


def staged(root: Path) -> list[Path]:
    """The staged episode files of the collection at `root`, in episode order; one line if it is not one."""
    root = Path(root)
    if not (root / COLLECTION_FILE).is_file():
        raise UserError(f"{root}: not a collection (no {COLLECTION_FILE}); merge joins what collect or plan --record wrote")
    saved = json.loads((root / COLLECTION_FILE).read_text())
    files = sorted((root / STAGING).glob("episode_*.npz"))
    want = int(saved.get("episodes", len(files)))
    if len(files) < want or not (root / "meta" / "info.json").is_file():
        raise UserError(f"{root}: an unfinished collection ({len(files)} of {want} episodes staged); finish it "
                        "(rerun its collect) before merging it")
    return files[:want]


def fps_of(root: Path) -> int:
    return int(json.loads((Path(root) / "meta" / "info.json").read_text())["fps"])


def save_collection(out: Path, episodes: list[Episode], record: dict, fps: int) -> None:
    """Episodes recorded elsewhere (plan --record) written as a collection: staged, then the dataset, then
    `collect.json` (`record`: at least env and env_kwargs), last, so a half-written folder is no collection."""
    out = Path(out)
    (out / STAGING).mkdir(parents=True, exist_ok=True)
    for e, ep in enumerate(episodes):
        ep.save(out / STAGING / f"episode_{e:06d}.npz")
    write_dataset(out, episodes, fps=fps)
    atomic_write(out / COLLECTION_FILE, json.dumps({**record, "episodes": len(episodes)}, indent=2))


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)  # the staged file is written once and never changed: a hard link is a copy
    except OSError:
        shutil.copyfile(src, dst)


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
    env, fps = recorded_env(sources[0]), fps_of(sources[0])
    first = Episode.load(files[0][0])
    shape = _shapes(first)
    for s, fs in zip(sources[1:], files[1:]):
        if recorded_env(s) != env:
            raise UserError(f"{s}: recorded in {recorded_env(s)}, {sources[0]} in {env}; merge joins episodes of one env")
        if fps_of(s) != fps:
            raise UserError(f"{s}: {fps_of(s)} fps, {sources[0]} {fps}; merge joins episodes of one frame rate")
        if _shapes(Episode.load(fs[0])) != shape:
            raise UserError(f"{s}: frames, actions and states of shapes {_shapes(Episode.load(fs[0]))}, "
                            f"{sources[0]}'s {shape}; merge joins episodes of one env")
    (out / STAGING).mkdir(parents=True)
    order = [f for fs in files for f in fs]
    for e, f in enumerate(order):
        _link(f, out / STAGING / f"episode_{e:06d}.npz")
    episodes = [Episode.load(f) for f in order]
    write_dataset(out, episodes, fps=fps)
    atomic_write(out / COLLECTION_FILE, json.dumps({**env, "policy": "merge", "episodes": len(order),
                                                   "merged": [{"from": str(s), "episodes": len(fs)}
                                                              for s, fs in zip(sources, files)]}, indent=2))
    return {"episodes": len(order), "frames": sum(len(ep.frames) for ep in episodes)}


def _shapes(ep: Episode) -> tuple:
    return ep.frames.shape[1:], ep.action.shape[1:], None if ep.state is None else ep.state.shape[1:]
