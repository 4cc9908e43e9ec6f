"""A collection written episode by episode by a loop other than collect's (`plan --record`), resumable as
collect is: each episode is staged as it ends, with what the loop kept about it, and a rerun with the same
options goes on from the first episode not staged; the dataset and `collect.json` are written at the end,
`collect.json` last, so a folder without it is an unfinished recording, never a collection."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..formats.lerobot_writer import COLLECTION_FILE, STAGING, Episode, staged_file, write_dataset
from ..infra.errors import UserError
from ..infra.jsonio import atomic_write

RECORDING = "recording.json"  # under STAGING: what the recording is (its options), compared on a resume


def check_new(out: Path, flag: str = "--out") -> None:
    """`out` is a new or empty folder: a collection is never written over another's files."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{flag} {out}: not a new or empty folder; give a new one")


def check_recording(out: Path, flag: str = "--record") -> None:
    """`out` is a new or empty folder, or an unfinished recording (to resume): checked before any work."""
    out = Path(out)
    if (out / COLLECTION_FILE).is_file():
        raise UserError(f"{flag} {out}: holds a finished collection; give a new folder "
                        "(thinkjepa-cache merge joins collections)")
    if not (out / STAGING / RECORDING).is_file():
        check_new(out, flag)


def check_renders_alike(root: Path, first: np.ndarray, env_id: str, seed: int) -> None:
    """A collection resumed or extended is rendered as it was recorded: its first staged frame (episode 0's
    reset) is the one the env renders now. Options cannot catch a change of the env's code (a camera moved,
    another renderer version), which would mix two pictures of one env under one collect.json."""
    path = staged_file(root, 0)
    if path.is_file() and not np.array_equal(Episode.load(path).frames[0], first):
        raise UserError(f"{root}: --env {env_id} renders episode 0's first frame (seed {seed}) differently from "
                        "when this collection was recorded (its code or its renderer changed); record into a new folder")


def extra_file(root: Path, e: int) -> Path:
    """Beside staged episode e, what the recording loop kept about it (JSON), written after the episode."""
    return staged_file(root, e).with_suffix(".json")


class Recording:
    """The episodes of one recording at `root`; `options`: what makes two runs the same recording (JSON)."""

    def __init__(self, root: Path, options: dict, flag: str = "--record"):
        self.root, self.flag = Path(root), flag
        self.options = json.loads(json.dumps(options))  # as it reads back from the file
        check_recording(self.root, flag)

    def open(self, episodes: int, first: np.ndarray) -> list[dict]:
        """Start the recording, or resume it: the kept dicts of the episodes already staged, in order.
        `first`: the env's frame at episode 0's reset now. A recording made with other options, rendered
        otherwise, or holding more episodes than `episodes`, is one line."""
        path = self.root / STAGING / RECORDING
        if path.is_file():
            saved = json.loads(path.read_text())
            diff = sorted(k for k in self.options.keys() | saved.keys() if saved.get(k) != self.options.get(k))
            if diff:
                raise UserError(f"{self.flag} {self.root}: an unfinished recording made with other options "
                                f"({', '.join(f'{k}={saved.get(k)!r}' for k in diff)}); rerun with them to resume, "
                                "or give a new folder")
        else:
            (self.root / STAGING).mkdir(parents=True, exist_ok=True)
            atomic_write(path, json.dumps(self.options, indent=2))
        check_renders_alike(self.root, first, self.options["env"], self.options["seed"])
        kept = []
        while extra_file(self.root, len(kept)).is_file():
            kept.append(json.loads(extra_file(self.root, len(kept)).read_text()))
        if len(kept) > episodes:
            raise UserError(f"{self.flag} {self.root}: holds {len(kept)} recorded episodes; {episodes} would shrink it "
                            f"(ask for {len(kept)} or more to resume, or give a new folder)")
        return kept

    def add(self, e: int, episode: Episode, kept: dict) -> None:
        """Stage episode `e` and what the loop kept about it (the JSON last: it marks the episode done)."""
        episode.save(staged_file(self.root, e))
        atomic_write(extra_file(self.root, e), json.dumps(kept))

    def finish(self, episodes: int, fps: int) -> None:
        """The LeRobot dataset of the staged episodes, then collect.json (the options and the count)."""
        write_dataset(self.root, [Episode.load(staged_file(self.root, e)) for e in range(episodes)], fps=fps)
        atomic_write(self.root / COLLECTION_FILE, json.dumps({**self.options, "episodes": episodes}, indent=2))
