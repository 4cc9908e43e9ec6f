"""The planning table (docs/planning.md): learned runs, random actions and the oracle on the same seeded
episodes, through `thinkjepa-train plan` as a user runs it, one row each: success, final true distance,
steps, the distance the episodes started at (where a planner that moved nothing ends), in how many of the
same episodes it ended nearer than random actions did, the closed-loop
prediction error beside persistence's (mean L1, and eval's latent FD), latent-vs-true r, and seconds per control
step split into encode, search and env.

usage: python benchmarks/planning_table.py --run NAME=RUN [--run NAME=RUN ...] [--vlm-goal NAME] [--env ID [--env-kwargs JSON]]
           [--episodes 24] [--seed 100] [--max-steps 30] [--goal-steps N [--goal-policy P]]
           [--oracle "PLAN OPTIONS" | --no-oracle] [--out DIR] [-- PLAN OPTIONS...]
Each RUN is a rollout run trained on a LeRobot store of the env; `--vlm-goal NAME` adds a row for that run
planned with --vlm-goal. Options after `--` go to every learned row's `plan` (--samples, --horizon, ...).
plan.json of each row is kept under --out (default: a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def plan_row(out: Path, args: list[str]) -> dict:
    """One `plan` run (no videos) -> its plan.json, with the wall time it took."""
    cmd = [str(Path(sys.executable).parent / "thinkjepa-train"), "plan", "--out", str(out), "--no-video", "--no-trackers", *args]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    res = json.loads((out / "plan.json").read_text())
    res["wall_s"] = time.perf_counter() - t0
    return res


def nearer(res: dict, random: dict | None) -> str:
    """In how many of the same seeded episodes the row ended nearer the goal than random actions did: a
    paired count, which a mean over episodes whose spread is as large as the gap does not give."""
    if random is None or res is random:
        return ""
    pairs = [(e["final_distance"], r["final_distance"]) for e, r in zip(res["episodes"], random["episodes"])
             if e["seed"] == r["seed"]]
    return f"{sum(a < b for a, b in pairs)}/{len(pairs)}"


def row_line(name: str, res: dict, random: dict | None = None) -> str:
    s, eps = res["summary"], res["episodes"]
    wins = sum(e["success"] for e in eps)
    sec = s["seconds_per_step"]

    def pm(key, fmt="{:.3f}"):
        m = s[key]
        return "" if m["mean"] is None else f"{fmt.format(m['mean'])} ± {fmt.format(m['std'])}"

    def pair(model, persistence):
        pred, still = s[model]["mean"], s[persistence]["mean"]
        return "" if pred is None else f"{pred:.4f} / {still:.4f} ({pred / still:.2f}x)"

    closed = f"{pair('prediction_error', 'persistence_error')} | {pair('prediction_fd', 'persistence_fd')}"
    r = "" if s["latent_true_r"] is None else f"{s['latent_true_r']:+.2f}"
    step = " / ".join(f"{sec[k]:.3f}" for k in ("encode", "search", "env"))
    start = [e["true"][0] for e in eps]  # where the episodes began: a planner that moved nothing ends there
    return (f"| {name} | {wins}/{len(eps)} | {sum(start) / len(start):.3f} | {pm('final_distance')} | {pm('steps', '{:.1f}')} "
            f"| {nearer(res, random)} | {closed} | {r} | {step} |")


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", default=[], help="NAME=RUN: a learned row")
    ap.add_argument("--vlm-goal", action="append", default=[], help="NAME: also plan that run with --vlm-goal")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--max-steps", type=int, default=30)
    ap.add_argument("--env", default="thinkjepa/Pusher-v0")
    ap.add_argument("--env-kwargs", default="{}", help="every row's plan --env-kwargs (the collection's: its collect.json)")
    ap.add_argument("--models", default="tiny")
    ap.add_argument("--oracle", default="--samples 48 --horizon 6 --iterations 3",
                    help="the oracle row's plan options (it steps the simulator for every candidate)")
    ap.add_argument("--no-oracle", action="store_true", help="no oracle row (an env without snapshots and a true distance, or to save its time)")
    ap.add_argument("--goal-steps", type=int, default=0, help="every row's plan --goal-steps (0: the env's own goal)")
    ap.add_argument("--goal-policy", default="random")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    runs = dict(item.split("=", 1) for item in args.run)
    if any(name not in runs for name in args.vlm_goal):
        ap.error(f"--vlm-goal names a row that no --run gives: {args.vlm_goal}")
    common = ["--env", args.env, "--env-kwargs", args.env_kwargs, "--episodes", str(args.episodes), "--seed", str(args.seed), "--max-steps", str(args.max_steps),
              "--goal-steps", str(args.goal_steps), "--goal-policy", args.goal_policy]
    rows = [(name, ["--run", path, "--models", args.models, *extra]) for name, path in runs.items()]
    rows += [(f"{name} --vlm-goal", ["--run", runs[name], "--models", args.models, "--vlm-goal", *extra]) for name in args.vlm_goal]
    rows.insert(0, ("random", ["--baseline", "random"]))  # first: the other rows are counted against it, episode by episode
    if not args.no_oracle:
        rows += [("oracle", ["--baseline", "oracle", *args.oracle.split()])]
    with tempfile.TemporaryDirectory(prefix="thinkjepa-plan-table-") as tmp:
        out = args.out or Path(tmp)
        goal = f"goal {args.goal_steps} {args.goal_policy} steps ahead" if args.goal_steps else "the env's own goal"
        print(f"{args.env} {args.env_kwargs}, {goal}, episodes seeded {args.seed}..{args.seed + args.episodes - 1}, at most {args.max_steps} steps; "
              f"learned rows' extra plan options: {' '.join(extra) or '(plan defaults)'}")
        print("| planner | success | start distance | final distance | steps | nearer than random (same episodes) | "
              "closed loop, L1: model / persistence | closed loop, FD | latent-true r | s per control step: encode / search / env |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        random = None
        for name, row in rows:
            res = plan_row(out / name.replace(" ", "").replace("-", "_"), common + row)
            random = random or res
            print(row_line(name, res, random), flush=True)


if __name__ == "__main__":
    main()
