"""`plan`: closed-loop control toward a goal with a trained rollout run (or a baseline), in an environment."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..planning.options import COST, SolverOptions
from .app import app
from .run_options import Trackers

DEFAULT = SolverOptions()


@app.command()
def plan(
    out: Path = typer.Option(..., "--out", help="Folder for plan.json, latent-cost.png and one mp4 per episode."),
    run: Optional[Path] = typer.Option(None, "--run", help="A trained rollout run (fit --task rollout on a LeRobot store)."),
    baseline: str = typer.Option("", help="Instead of a run: oracle (the env's own simulator as the model) or random."),
    env: str = typer.Option("thinkjepa/Pusher-v0", help="Gymnasium environment id with image observations and a goal image."),
    env_kwargs: str = typer.Option("{}", help="JSON object of keyword arguments for gymnasium.make."),
    episodes: int = typer.Option(4, help="Episodes, seeded seed, seed+1, ..."),
    seed: int = typer.Option(0, help="Seed of the first episode's reset and of the solver."),
    max_steps: int = typer.Option(30, help="Environment steps per episode at most."),
    solver: str = typer.Option("cem", help="cem | mppi | gd."),
    horizon: int = typer.Option(DEFAULT.horizon, help="Planned steps (a multiple of the run's rollout block)."),
    samples: int = typer.Option(DEFAULT.samples, help="Candidate sequences per iteration (gd: sequences optimised)."),
    iterations: int = typer.Option(DEFAULT.iterations, help="Solver iterations per control step."),
    elites: int = typer.Option(DEFAULT.elites, help="cem: candidates kept to refit the distribution."),
    noise_beta: float = typer.Option(DEFAULT.noise_beta, help="The candidates' noise along the horizon: 0 white (an "
                                     "independent draw per step), 2-3 smooth (iCEM's colored noise, power ~ 1/f^beta)."),
    execute: int = typer.Option(1, help="Actions executed per plan before replanning."),
    cost: str = typer.Option(COST, help="Latent cost: l1-all or l2-all, the mean over every predicted step of its "
                             "distance to the goal's latent (eb_jepa's); l1 (V-JEPA 2-AC's) or l2, the last step's only."),
    models: Optional[str] = typer.Option(None, help="paper | tiny | DIR: the encoders that built the run's store."),
    checkpoint: Optional[str] = typer.Option(None, help="best | last (default: the run's --select)."),
    store: Optional[str] = typer.Option(None, help="The run's store where it is now (default: the path the run recorded)."),
    device: str = typer.Option("auto", help="auto | cpu | cuda[:N] | mps."),
    no_video: bool = typer.Option(False, "--no-video", help="No mp4 per episode."),
    goal_steps: int = typer.Option(0, help="0: the env's own goal. N: the state N steps of --goal-policy ahead of "
                                   "the reset state (DINO-WM's evaluation: a goal within reach); success is "
                                   "the env's distance_to() it below its tolerance."),
    goal_policy: str = typer.Option("random", help="--goal-steps' data policy: one of collect's built-in ones."),
    vlm_goal: bool = typer.Option(False, "--vlm-goal", help="The VLM also sees the goal image (as its last two "
                                  "sampled frames); by default it sees only what has been observed."),
    record: Optional[Path] = typer.Option(None, help="Also write the episodes into this folder as a collection "
                                          "(a LeRobot dataset, as collect writes one): the planner's own data, "
                                          "for `thinkjepa-cache merge` and another fit (a DAgger round). "
                                          "Staged per episode: a killed plan resumes when rerun with the same options."),
    trackers: Trackers = True,
) -> None:
    """Model-predictive control: encode the observed block and the goal, search actions with the predictor
    in latent space, execute, repeat -> plan.json (per episode and mean ± std), latent-cost.png, mp4s."""
    from thinkjepa_cache.envs.collect import make_env, parse_env_kwargs
    from thinkjepa_cache.envs.recording import check_recording
    from thinkjepa_cache.infra.errors import UserError

    from ..experiments.planning import check_plan_out, check_plannable, make_world, mirror, plan_episodes, with_goal
    from ..planning.options import check_loop
    from ..planning.solvers import get_solver

    opts = SolverOptions(horizon=horizon, samples=samples, iterations=iterations, elites=elites, noise_beta=noise_beta)
    get_solver(solver, opts)  # bad solver options: one line, before anything is loaded
    check_loop(episodes, max_steps, execute, horizon, seed)
    if run is not None and baseline:
        raise UserError("give --run or --baseline, not both")
    if vlm_goal and run is None:
        raise UserError("--vlm-goal is an input of a run's VLM; give --run")
    if store and run is None:
        raise UserError("--store is the store a --run was trained on; give --run")
    check_plan_out(out)
    kwargs = parse_env_kwargs(env_kwargs)
    if record is not None:
        check_recording(record)
    environment = make_env(env, kwargs)
    try:
        environment = with_goal(environment, goal_steps, goal_policy)
        check_plannable(environment, env, seed)  # Box actions, pixels, a goal image: before the run is loaded
        opened = None
        if run is not None:
            from ..run.trained import Run

            opened = Run.open(run, checkpoint, store=store, device=device)
        world = make_world(environment, opened, baseline, models, cost, vlm_goal)
        res = plan_episodes(environment, world, solver, opts, episodes, seed, max_steps, execute, out,
                            video=not no_video, echo=typer.echo, record=record,
                            recorded={"env": env, "env_kwargs": kwargs, "policy": f"plan --run {run}" if run else f"plan --baseline {baseline}"})
    finally:
        environment.close()
    if run is not None:
        mirror(run, res, out, trackers)
    s = res["summary"]
    typer.echo(f"{out}: success {s['success']['mean']:.2f} ± {s['success']['std']:.2f} over {episodes} episodes, "
               f"final distance {s['final_distance']['mean']:.3f} ± {s['final_distance']['std']:.3f}; "
               f"seconds per control step: " + ", ".join(f"{k} {v:.3f}" for k, v in s["seconds_per_step"].items() if v))
