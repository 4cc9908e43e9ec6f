"""The `plan` experiment: the world to search with, seeded episodes in closed loop, and what they record
(plan.json, latent-cost.png, an mp4 per episode)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from thinkjepa_cache.errors import UserError

from .mpc import EpisodeRecord, Planner, run_episode, summary
from .options import SolverOptions
from .solvers import get_solver
from .worlds import LatentWorld, OracleWorld

BASELINES = ("oracle", "random")


def make_world(env, run=None, baseline: str = "", models: str | None = None, cost: str = "l1"):
    """The world to search with: the run's predictor, the env's simulator (oracle), or none (random)."""
    if baseline and baseline not in BASELINES:
        raise UserError(f"--baseline must be one of {', '.join(BASELINES)}, got {baseline!r}")
    if baseline == "random":
        return None
    if baseline == "oracle":
        return OracleWorld(env)
    if run is None:
        raise UserError("plan needs --run RUN (a trained rollout run) or --baseline oracle|random")
    return LatentWorld(run, models=models, cost=cost)


def plan_episodes(env, world, solver_name: str, opts: SolverOptions, episodes: int, seed: int, max_steps: int,
                  execute: int, out: Path | None = None, video: bool = True, echo=lambda *a: None) -> dict:
    """Seeded episodes (seed, seed+1, ...) in closed loop; writes plan.json, latent-cost.png and one mp4
    per episode (the observation beside the goal) under `out` when given."""
    from thinkjepa_cache.collect import image_of

    obs, info = env.reset(seed=seed)
    image_of(obs, env)  # an env without pixels: one line, before any work
    planner = None
    if world is not None:
        world.check_env(env)
        world.check_horizon(opts.horizon)
        planner = Planner(world, get_solver(solver_name, opts), env.action_space.low, env.action_space.high,
                          execute=execute, seed=seed)
    if "goal_image" not in info:
        raise UserError(f"{env.spec.id if env.spec else env}: reset() gives no info['goal_image'] to plan toward")
    records: list[EpisodeRecord] = []
    for k in range(episodes):
        frames: list[np.ndarray] = []
        rec = run_episode(env, planner, seed + k, max_steps, on_frame=(lambda f, g: frames.append(np.concatenate([f, g], 1)))
                          if video and out is not None else None)
        records.append(rec)
        echo(f"episode {k} (seed {seed + k}): {'success' if rec.success else 'no success'} in {rec.steps} steps, "
             f"final distance {rec.final_distance:.3f}")
        if frames and out is not None:
            from thinkjepa_cache.video import write_mp4

            out.mkdir(parents=True, exist_ok=True)
            write_mp4(out / f"episode-{k:03d}.mp4", np.stack(frames), int(env.metadata.get("render_fps") or 10))
    result = {"solver": solver_name if world is not None else None, "options": asdict(opts), "execute": execute,
              "max_steps": max_steps, "seed": seed, "summary": summary(records),
              "episodes": [r.to_dict() for r in records]}
    if out is not None:
        from thinkjepa_cache.jsonio import atomic_write

        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "plan.json", json.dumps(result, indent=1))
        cost_plot(records, out / "latent-cost.png")
    return result


def cost_plot(records: list[EpisodeRecord], path: Path) -> None:
    """The world's distance to the goal (and the env's true one) against control steps, per episode."""
    from ..plots import pyplot, save_figure

    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    for r in records:
        if r.latent:
            a.plot(r.latent, alpha=0.7)
        b.plot(r.true, alpha=0.7)
    a.set(title="the planner's distance to the goal\n(latent for a run; the true one for the oracle)", xlabel="control step")
    b.set(title="true distance to the goal (m)", xlabel="control step")
    fig.tight_layout()
    save_figure(fig, path)
