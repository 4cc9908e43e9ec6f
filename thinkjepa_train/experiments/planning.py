"""The `plan` experiment: the world to search with, seeded episodes in closed loop, and what they record
(plan.json, latent-cost.png, an mp4 per episode)."""

from __future__ import annotations

import json
import re
from dataclasses import asdict
from pathlib import Path

import numpy as np

from thinkjepa_cache.envs.collect import box_actions, first_reset, image_of, make_env, parse_env_kwargs
from thinkjepa_cache.envs.goal_image import GoalAhead
from thinkjepa_cache.envs.recording import Recording, check_recording
from thinkjepa_cache.formats.video import write_mp4
from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.infra.jsonio import atomic_write

from ..models.kinds import uses_vlm
from ..planning.mpc import EpisodeRecord, Planner, predicted_for, run_episode, summary
from ..planning.options import BASELINES, COST, PLAN_METRICS, PlanSpec, SolverOptions, check_loop
from ..planning.solvers import get_solver
from ..planning.worlds import LatentWorld, OracleWorld
from ..run.trained import Run
from ..training import tracking
from ..viz.drawing import pca_rgb
from ..viz.plots import pyplot, save_figure


def make_world(env, run=None, baseline: str = "", models: str | None = None, cost: str = COST, vlm_goal: bool = False):
    """The world to search with: the run's predictor, the env's simulator (oracle), or none (random)."""
    if baseline and baseline not in BASELINES:
        raise UserError(f"--baseline must be one of {', '.join(BASELINES)}, got {baseline!r}")
    if baseline == "random":
        return None
    if baseline == "oracle":
        return OracleWorld(env)
    if run is None:
        raise UserError("plan needs --run RUN (a trained rollout run) or --baseline oracle|random")
    return LatentWorld(run, models=models, cost=cost, vlm_goal=vlm_goal)


def with_goal(env, goal_steps: int = 0, goal_policy: str = "random"):
    """`env` planned toward its own goal (goal_steps 0) or toward where `goal_steps` steps of a data policy
    take it (GoalAhead): a refused env is closed before the one line."""
    if not goal_steps:
        return env
    try:
        return GoalAhead(env, goal_steps, goal_policy)
    except UserError:
        env.close()
        raise


def plan_episodes(env, world, solver_name: str, opts: SolverOptions, episodes: int, seed: int, max_steps: int,
                  execute: int, out: Path | None = None, video: bool = True, echo=lambda *a: None,
                  record: Path | None = None, recorded: dict | None = None) -> dict:
    """Seeded episodes (seed, seed+1, ...) in closed loop; writes plan.json, latent-cost.png and one mp4
    per episode (the observation beside the goal, and the observed latent beside the predicted one) under
    `out` when given. `record`: a folder where the episodes are also written as a collection (a LeRobot
    dataset, as collect writes one; `recorded`: its collect.json, at least the env and env_kwargs), each
    episode staged as it ends: a rerun with the same options resumes it (recording.py), the episodes
    already recorded are not planned again (their videos are those the first run wrote)."""
    if out is not None:
        check_plan_out(out)  # its old videos are removed below: only in a folder plan wrote
    if record is not None:
        if not recorded or "env" not in recorded:
            raise ValueError("plan_episodes(record=...) needs recorded={'env': ..., 'env_kwargs': ...}")
        check_recording(record)
    first = check_plannable(env, env.spec.id if env.spec else str(env), seed)  # Box actions, pixels, a goal image
    planner = None
    if world is not None:
        world.check_env(env)
        world.check_horizon(opts.horizon)
        planner = Planner(world, get_solver(solver_name, opts), env.action_space.low, env.action_space.high,
                          execute=execute, seed=seed)
    if getattr(world, "latent", False):
        world.record = True  # the latent trace: the closed-loop prediction error and the videos' latent panels
    ahead = {"steps": env.steps, "policy": env.policy} if isinstance(env, GoalAhead) else None  # None: the env's own
    fps = int(env.metadata.get("render_fps") or 10)
    records: list[EpisodeRecord] = []
    recording = None
    if record is not None:
        recording = Recording(record, {**recorded, "seed": seed, "max_steps": max_steps, "goal": ahead,
                                       "solver": solver_name if world is not None else None, "options": asdict(opts),
                                       "execute": execute})
        records = [EpisodeRecord(**kept) for kept in recording.open(episodes, first)]
        if records:
            echo(f"{record}: resuming after {len(records)} recorded episodes")
    for k in range(len(records), episodes):
        frames: list[tuple[np.ndarray, np.ndarray]] = []  # (observation, goal) after each env step
        tape = [] if recording is not None else None
        rec = run_episode(env, planner, seed + k, max_steps, on_frame=(lambda f, g: frames.append((f, g)))
                          if video and out is not None else None, tape=tape)
        if recording is not None:
            recording.add(k, tape[0], rec.to_dict())
        records.append(rec)
        echo(f"episode {k} (seed {seed + k}): {'success' if rec.success else 'no success'} in {rec.steps} steps, "
             f"final distance {rec.final_distance:.3f}")
        if frames and out is not None:
            drawn = episode_frames(frames, getattr(world, "trace", []), execute, world)
            out.mkdir(parents=True, exist_ok=True)
            write_mp4(out / f"episode-{k:03d}.mp4", drawn, fps)
    spec = env.spec  # the make call's id and keyword arguments (a frame skip changes what one step is)
    made = {"id": spec.id, "kwargs": json.loads(json.dumps({k: v for k, v in spec.kwargs.items() if k != "render_mode"},
                                                          default=repr))} if spec else None  # a registered object: its repr
    result = {"env": made, "solver": solver_name if world is not None else None, "options": asdict(opts), "execute": execute,
              "max_steps": max_steps, "seed": seed, "goal": ahead, "summary": summary(records),
              "episodes": [r.to_dict() for r in records]}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for old in out.glob("episode-*.mp4"):  # an earlier plan's videos beyond this one's episodes (ours: checked)
            if not (video and int(old.stem.split("-")[1]) < episodes):
                old.unlink()
        atomic_write(out / "plan.json", json.dumps(result, indent=1))
        cost_plot(records, out / "latent-cost.png")
    if recording is not None:
        recording.finish(episodes, fps)
    return result


PLAN_FILES = re.compile(r"plan\.json|latent-cost\.png|episode-\d{3,}\.mp4")  # all that plan writes into --out


def check_plan_out(out: Path) -> None:
    """--out is a new folder, or one an earlier `plan` wrote (only plan's files; a killed plan's have no
    plan.json yet), which is replaced; a file, or a folder holding anything else, is refused before any work."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: a file, not a folder; plan writes plan.json, latent-cost.png and mp4s into a folder")
    if out.is_dir():
        names = [p.name for p in out.iterdir()]
        foreign = [n for n in names if not PLAN_FILES.fullmatch(n)]
        if foreign:
            raise UserError(f"--out {out}: not empty and not a plan folder (it holds {', '.join(sorted(foreign)[:3])}); "
                            "plan replaces only a folder an earlier plan wrote: give a new --out")


def episode_frames(frames: list[tuple[np.ndarray, np.ndarray]], trace: list[dict], execute: int, world) -> np.ndarray:
    """The episode's video [T, H, W', 3]: after each env step the observation and the goal; with a latent
    world also the latent observed at the latest control step and the one a plan predicted for that moment
    (black where none did), in render's PCA-to-RGB view fitted on the episode's observed latents."""
    drawn = []
    if trace:
        observed = np.stack([t["observed"] for t in trace])  # [C, P, D]
        steps = len(trace[0].get("predicted", ()))
        hits = [predicted_for(c, execute, world.f, steps) for c in range(len(trace))]
        missing = np.array([not (h and "predicted" in trace[h[0]]) for h in hits])
        predicted = np.stack([observed[c] if missing[c] else trace[h[0]]["predicted"][h[1]] for c, h in enumerate(hits)])
        obs_rgb, pred_rgb = pca_rgb(observed, predicted, world.run.data.layout.grid)
        pred_rgb[missing] = 0.0
    for t, (frame, goal) in enumerate(frames, start=1):
        panels = [frame, goal]
        if trace:
            c = min(t // execute, len(trace) - 1)  # the latest control step at or before env step t
            panels += [upscale(obs_rgb[c], frame.shape[:2]), upscale(pred_rgb[c], frame.shape[:2])]
        drawn.append(np.concatenate(panels, 1))
    return np.stack(drawn)


def upscale(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """[rows, cols, 3] in [0, 1] -> [H, W, 3] uint8, each patch a block (nearest)."""
    rows = (np.arange(hw[0]) * rgb.shape[0]) // hw[0]
    cols = (np.arange(hw[1]) * rgb.shape[1]) // hw[1]
    return (rgb[rows][:, cols] * 255).round().astype(np.uint8)


def plan_cell(spec: PlanSpec, run_dir: Path, device: str) -> dict[str, float]:
    """A planning grid's cell after its fit: the run planned with each of the spec's solvers (plan.json
    under RUN/plan-<solver>, no videos) -> {"<metric>@<solver>": mean over the episodes}."""
    run = Run.open(run_dir, device=device)
    metrics: dict[str, float] = {}
    for solver in spec.solvers:
        baseline = solver if solver in BASELINES else ""
        env = with_goal(make_env(spec.env, parse_env_kwargs(spec.env_kwargs)), spec.goal_steps, spec.goal_policy)
        try:
            world = make_world(env, None if baseline else run, baseline, spec.models or None, spec.cost,
                               spec.vlm_goal and not baseline and uses_vlm(run.config))
            res = plan_episodes(env, world, "cem" if baseline else solver, spec.solver_options(), spec.episodes, spec.seed,
                                spec.max_steps, spec.execute, run_dir / f"plan-{solver}", video=False)
        finally:
            env.close()
        metrics.update({f"{m}@{solver}": res["summary"][m]["mean"] for m in PLAN_METRICS
                        if res["summary"][m]["mean"] is not None})
    return metrics


def mirror(run_path: Path, result: dict, out: Path, enabled: bool = True) -> None:
    """plan's summary, picture and videos into the trackers the run's `fit` started (keys plan-<solver>/...)."""
    prefix = f"plan-{result['solver']}"
    s = result["summary"]
    values = {f"{prefix}/{k}": v["mean"] for k, v in s.items() if isinstance(v, dict) and "mean" in v and v["mean"] is not None}
    if s.get("latent_true_r") is not None:
        values[f"{prefix}/latent_true_r"] = s["latent_true_r"]
    with tracking.follow(run_path, enabled) as trackers:
        step = tracking.last_step(run_path)
        trackers.log(values, step)
        trackers.media([out / "latent-cost.png", *sorted(out.glob("episode-*.mp4"))], prefix, step)


def cost_plot(records: list[EpisodeRecord], path: Path) -> None:
    """The world's distance to the goal (and the env's true one) against control steps, per episode."""
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    for r in records:
        if r.latent:
            a.plot(r.latent, alpha=0.7)
        b.plot(r.true, alpha=0.7)
    a.set(title="latent distance to the goal", xlabel="control step")
    b.set(title="true distance to the goal (m)", xlabel="control step")
    fig.tight_layout()
    save_figure(fig, path)


def check_plan_options(spec: PlanSpec, where: str) -> None:
    """Every [plan] number and the solvers' options checked as `plan` checks its flags (a grid must not
    find them wrong after its cells have trained); the env itself is checked by check_plan_env."""
    try:
        check_loop(spec.episodes, spec.max_steps, spec.execute, spec.horizon, spec.seed)
        for solver in spec.solvers:
            if solver not in BASELINES:
                get_solver(solver, spec.solver_options())
        parse_env_kwargs(spec.env_kwargs)
    except UserError as e:  # plan's flags named as the grid's keys: --max-steps -> plan.max_steps
        raise UserError(f"{where}: " + re.sub(r"--([a-z-]+)", lambda m: "plan." + m[1].replace("-", "_"), str(e))) from None


def check_plan_env(spec: PlanSpec, where: str) -> None:
    """A grid's [plan] env made once, before any cell: it builds with its kwargs, acts in a Box, gives pixels
    and a goal image at reset (each one line naming the grid)."""
    try:
        env = with_goal(make_env(spec.env, parse_env_kwargs(spec.env_kwargs)), spec.goal_steps, spec.goal_policy)
        try:
            check_plannable(env, spec.env, spec.seed)
        finally:
            env.close()
    except UserError as e:
        raise UserError(f"{where}: {e}") from None


def check_plannable(env, env_id: str, seed: int) -> np.ndarray:
    """What the loop needs of an env (docs/planning.md, "An env to plan in"): Box actions, pixels, and a
    goal image in reset's info; returns the observation's image at reset with `seed`."""
    box_actions(env, env_id)
    obs, info = first_reset(env, env_id, seed)
    first = image_of(obs, env)
    if "goal_image" not in info:
        raise UserError(f"--env {env_id}: reset() gives no info['goal_image'] to plan toward")
    return first
