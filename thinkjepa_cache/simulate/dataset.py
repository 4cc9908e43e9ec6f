"""Write a Physion-layout dataset from simulated trials, so the Physion reader serves real and simulated data.

Layout under OUT:
  <Scenario>/mp4s-redyellow/<trial>.mp4   h264 video, agent red, patient yellow
  <Scenario>/contacts/<trial>.json        sidecar: label, per-frame contact flags, first-contact frame,
                                          the scene parameters and the seed that made them
  labels.csv                              Physion's columns: ("", "ground truth outcome") = (trial, True/False)
  simulate.json                           the options used
Labels are balanced per scenario by rejection: trial i intends outcome i % 2 == 0; scene parameters are
redrawn (seeded by scenario, trial and attempt) until the engine's contacts agree with the intention.
"""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
import shutil
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..formats.video import write_mp4
from ..infra.errors import UserError
from .engine import run_trial
from .options import SimOptions
from .scenarios import SCENARIOS, sample_params

MAX_ATTEMPTS = 200


def trial_name(scenario: str, index: int) -> str:
    return f"{scenario}_{index:04d}"


def trial_rng(seed: int, scenario: str, index: int, attempt: int) -> np.random.Generator:
    """A generator that depends only on (seed, scenario, trial, attempt), never on worker order."""
    return np.random.default_rng([seed, zlib.crc32(scenario.encode()), index, attempt])


def find_trial(opts: SimOptions, scenario: str, index: int) -> tuple[dict, int, bool]:
    """Draw parameters until the engine's outcome matches the intended one; returns (params, attempt, label)."""
    positive = index % 2 == 0
    for attempt in range(MAX_ATTEMPTS):
        params = sample_params(scenario, trial_rng(opts.seed, scenario, index, attempt), positive)
        if run_trial(params, opts.frames, opts.fps).label == positive:
            return params, attempt, positive
    raise RuntimeError(f"{scenario} trial {index}: no {'positive' if positive else 'negative'} scene in {MAX_ATTEMPTS} draws")


def _make_trial(args: tuple[SimOptions, str, int, str]) -> tuple[str, bool]:
    opts, scenario, index, out = args
    params, attempt, _ = find_trial(opts, scenario, index)
    res = run_trial(params, opts.frames, opts.fps, opts.size, render=True)
    name = trial_name(scenario, index)
    folder = Path(out) / scenario.capitalize()
    write_mp4(folder / "mp4s-redyellow" / f"{name}.mp4", res.frames, opts.fps, lossless=True)
    sidecar = {
        "trial": name, "scenario": scenario, "label": res.label, "first_contact_frame": res.first_contact_frame,
        "contact_frames": res.contact_frames.astype(int).tolist(), "seed": opts.seed, "attempt": attempt,
        "frames": opts.frames, "fps": opts.fps, "size": opts.size, "params": params,
    }
    (folder / "contacts" / f"{name}.json").write_text(json.dumps(sidecar, indent=1, sort_keys=True) + "\n")
    return name, res.label


def simulate_dataset(out: Path, opts: SimOptions, workers: int = 1, overwrite: bool = False, progress=lambda n=1: None) -> int:
    """Simulate and write the whole dataset; returns the number of trials. Writes into a temp folder first."""
    unknown = [s for s in opts.scenarios if s not in SCENARIOS]
    if unknown:
        raise UserError(f"unknown scenario(s) {', '.join(unknown)} (known: {', '.join(SCENARIOS)})")
    if opts.per_scenario < 1 or opts.frames < 2 or not 1 <= opts.fps <= 240 or opts.size < 16 or opts.size % 4:
        raise UserError("simulate needs --per-scenario >= 1, --frames >= 2, 1 <= --fps <= 240, --size >= 16 and a multiple of 4")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"{out} is not empty; choose an empty folder or pass --overwrite")
        if not (out / "simulate.json").is_file():  # --overwrite replaces only a dataset this command made
            raise UserError(f"{out} holds files that simulate did not write (no simulate.json); nothing was changed "
                            "there: choose an empty folder")
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    for s in opts.scenarios:
        (tmp / s.capitalize() / "mp4s-redyellow").mkdir(parents=True)
        (tmp / s.capitalize() / "contacts").mkdir(parents=True)
    jobs = [(opts, s, i, str(tmp)) for s in opts.scenarios for i in range(opts.per_scenario)]
    labels: dict[str, bool] = {}
    try:
        if workers > 1:
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                for name, label in pool.map(_make_trial, jobs):
                    labels[name] = label
                    progress()
        else:
            for job in jobs:
                name, label = _make_trial(job)
                labels[name] = label
                progress()
        with open(tmp / "labels.csv", "w", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(["", "ground truth outcome"])
            for name in sorted(labels):
                w.writerow([name, "True" if labels[name] else "False"])
        (tmp / "simulate.json").write_text(json.dumps(asdict(opts), indent=1, sort_keys=True) + "\n")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return len(labels)
