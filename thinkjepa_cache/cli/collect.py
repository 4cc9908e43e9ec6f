"""`thinkjepa-cache collect`: record a Gymnasium environment's episodes as a LeRobot v3.0 dataset.

The defaults are CollectOptions' (thinkjepa_cache/envs/collect.py)."""

from __future__ import annotations

from pathlib import Path

import typer

from ..envs.collect import CollectOptions
from ..infra.progress import progress_bar
from .app import app

DEFAULT = CollectOptions()


@app.command()
def collect(
    out: Path = typer.Option(..., "--out", help="Folder of the dataset (new, or a collection to resume or extend)."),
    env: str = typer.Option(DEFAULT.env, help="Gymnasium environment id with image observations (or render_mode rgb_array)."),
    episodes: int = typer.Option(DEFAULT.episodes, help="Episodes to record; episode e is reset with seed + e."),
    policy: str = typer.Option(DEFAULT.policy, help="random | near (uniform actions, the agent kept near the object) | push (random "
                               "pushes) | expert (a noisy scripted push to the goal) | mix:near=0.5,push=0.5 (per episode) | "
                               "module:callable, a factory (env, seed) -> policy(obs, info) -> action. near, push and expert "
                               "need push_state() on the env or a wrapper (docs/datasets.md)."),
    action_repeat: int = typer.Option(DEFAULT.action_repeat, help="random, near and push: hold each drawn action this many steps."),
    max_steps: int = typer.Option(DEFAULT.max_steps, help="Steps per episode at most (0: the env's own time limit)."),
    seed: int = typer.Option(DEFAULT.seed, help="Seed of the resets and the policy: the same seed gives the same dataset."),
    env_kwargs: str = typer.Option("{}", help="JSON object of keyword arguments for gymnasium.make."),
    task: str = typer.Option(DEFAULT.task, help="The episodes' task string (default: the env's own)."),
    clip_actions: bool = typer.Option(DEFAULT.clip_actions, "--clip-actions",
                                      help="Clip a policy's actions outside the action space (counted) instead of stopping."),
    no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
) -> None:
    """Record episodes (frames, actions, rewards, success, state) as a LeRobot v3.0 dataset; resumable."""
    from ..envs.collect import collect as run, parse_env_kwargs

    kwargs = parse_env_kwargs(env_kwargs)

    opts = CollectOptions(env=env, episodes=episodes, policy=policy, action_repeat=action_repeat, max_steps=max_steps,
                          seed=seed, env_kwargs=kwargs, task=task, clip_actions=clip_actions)
    with progress_bar("collect", episodes, not no_progress) as advance:
        res = run(out, opts, progress=advance)
    typer.echo(f"{out}: {res['episodes']} episodes ({res['resumed']} resumed), {res['frames']} frames, "
               f"{res['successes']} reached the goal" + (f", {res['clipped']} actions clipped" if res["clipped"] else ""))
