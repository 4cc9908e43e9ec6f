"""Planning in closed loop (docs/planning.md): with the env's simulator as the model the MPC loop reaches
the goal on nearly every seeded episode where random actions do not; a run trained on collected episodes
plans through the CLI and the Python API with each solver; what cannot be planned is one line, first."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import REPO, TESTS, run_captured
from datautil import small_pipeline
from thinkjepa_cache.envs.collect import CollectOptions, collect, make_env
from thinkjepa_cache.infra.errors import UserError
from thinkjepa_train.experiments.planning import plan_episodes
from thinkjepa_train.planning.options import SolverOptions
from thinkjepa_train.planning.worlds import OracleWorld

pytestmark = pytest.mark.integration
SEEDS = 4


def cli(main, *args) -> tuple[int, str, str]:
    return run_captured(main, args)


def train(*args):
    from thinkjepa_train.cli import main

    return cli(main, *args)


def test_with_the_simulator_as_the_model_mpc_reaches_the_goal_and_random_does_not():
    env = make_env("thinkjepa/Pusher-v0")
    opts = SolverOptions(horizon=5, samples=24, iterations=2, elites=4)
    oracle = plan_episodes(env, OracleWorld(env), "cem", opts, SEEDS, seed=100, max_steps=30, execute=1)
    rand = plan_episodes(env, None, "cem", opts, SEEDS, seed=100, max_steps=30, execute=1)
    env.close()
    won = [e["success"] for e in oracle["episodes"]]
    assert sum(won) >= SEEDS - 1, oracle["summary"]
    assert sum(e["success"] for e in rand["episodes"]) <= 1, rand["summary"]
    assert oracle["summary"]["final_distance"]["mean"] < rand["summary"]["final_distance"]["mean"]
    for e in oracle["episodes"]:
        assert e["seconds_per_step"]["search"] > 0 and len(e["true"]) >= 2


def test_the_oracle_plans_in_an_env_made_plannable_from_outside():
    """OracleWorld needs only get_state / set_state and a true distance, from the env or a wrapper: PushT
    (gym-pusht, none of them its own; envs/pusht.py) reaches goals 10 random steps ahead, stepped by its own
    step(); an env without snapshots is one line."""
    pytest.importorskip("gym_pusht", reason="the test extra installs gym-pusht")
    from thinkjepa_cache.envs.goal_image import GoalAhead

    env = GoalAhead(make_env("thinkjepa/PushT-v0"), steps=10)
    opts = SolverOptions(horizon=5, samples=24, iterations=2, elites=4)
    (got,) = plan_episodes(env, OracleWorld(env), "cem", opts, 1, seed=100, max_steps=10, execute=1)["episodes"]
    env.close()
    assert got["success"] and got["true"][-1] < 0.5 * got["true"][0], got["true"]  # 36 -> 7.5 board px in 6 steps when written
    with pytest.raises(UserError, match="get_state\\(\\) and set_state\\(\\)"):
        OracleWorld(gym.make("CartPole-v1"))


@pytest.mark.skipif(importlib.util.find_spec("panda_gym") is None, reason="the test extra installs panda-gym")
def test_the_oracle_reaches_pandas_own_goal_through_the_snapshots():
    """envs/panda.py's snapshots are what the oracle plans with: on PandaReach's own goal (the target) it reaches it."""
    env = make_env("thinkjepa/PandaReach-v0")
    opts = SolverOptions(horizon=4, samples=16, iterations=2, elites=4)
    (got,) = plan_episodes(env, OracleWorld(env), "cem", opts, 1, seed=101, max_steps=12, execute=1)["episodes"]
    env.close()
    assert got["success"] and got["true"][-1] < 0.05 < got["true"][0], got["true"]

@pytest.fixture(scope="module")
def pusher_run(tmp_path_factory, tiny_models):
    """A rollout run (tiny models, a small predictor) on 8 collected pusher episodes."""
    from thinkjepa_cache.cli import main as cache_main

    tmp = tmp_path_factory.mktemp("planning")
    collect(tmp / "data", CollectOptions(episodes=8, max_steps=24, action_repeat=3, seed=0))
    code, out, err = cli(cache_main, "build", "--dataset", small_pipeline(tmp, "pusher", {"max_enc_tokens = 512": "max_enc_tokens = 256"}),
                         "--root", tmp / "data", "--store", tmp / "s.zarr", "--no-progress", "--decode-workers", "0")
    assert code == 0, out + err
    code, _, err = train("fit", "--store", tmp / "s.zarr", "--out", tmp / "run", "--epochs", 2, "--dim", 32, "--depth", 1,
                         "--heads", 2, "--no-progress", "--tracker", "tensorboard")
    assert code == 0, err
    return tmp / "run"


def test_the_dynamics_probe_reads_a_rollout_store_and_scores_state_and_actions(pusher_run):
    """benchmarks/dynamics_probe.py as a user runs it on a collected store: a row per input, FD and MSE ratios."""
    out = subprocess.run([sys.executable, str(REPO / "benchmarks" / "dynamics_probe.py"), str(pusher_run.parent / "s.zarr"),
                          "--epochs", "2"], capture_output=True, text=True, timeout=300, check=True).stdout
    rows = {line.split()[1]: line.split() for line in out.splitlines()[1:]}
    assert set(rows) == {"action", "state"}, out  # the pusher records its state: both probes run
    for cols in rows.values():
        persistence, fd_ratio, mse_ratio = float(cols[3]), float(cols[5]), float(cols[8])
        assert persistence > 0 and fd_ratio > 0 and mse_ratio > 0, out


@pytest.mark.parametrize("solver", ["mppi", "gd"])
def test_each_solver_plans_a_step_through_the_cli(pusher_run, tmp_path, solver):
    """The solvers' search is checked in the unit tier; here each runs through plan (one control step)."""
    out = tmp_path / "plan"
    code, _, err = train("plan", "--run", pusher_run, "--episodes", 1, "--max-steps", 1, "--solver", solver, "--horizon", 8,
                         "--samples", 8, "--iterations", 2, "--elites", 2, "--models", "tiny", "--out", out, "--no-video")
    assert code == 0, err
    res = json.loads((out / "plan.json").read_text())
    assert res["solver"] == solver and res["episodes"][0]["steps"] == 1 and not list(out.glob("*.mp4"))


def test_a_trained_run_plans_in_closed_loop(pusher_run, tmp_path):
    out, solver = tmp_path / "plan", "cem"
    code, stdout, err = train("plan", "--run", pusher_run, "--episodes", 1, "--max-steps", 3, "--solver", solver,
                              "--horizon", 8, "--samples", 8, "--iterations", 2, "--elites", 2, "--models", "tiny",
                              "--out", out, "--seed", 3)
    assert code == 0, err
    res = json.loads((out / "plan.json").read_text())
    ep = res["episodes"][0]
    assert res["solver"] == solver and ep["steps"] == 3 and len(ep["latent"]) == 4  # before each step, and at the end
    assert ep["final_latent_distance"] == ep["latent"][-1] and ep["final_latent_distance"] > 0
    assert all(ep["seconds_per_step"][k] > 0 for k in ("encode", "search", "predictor", "env"))
    assert (out / "latent-cost.png").is_file() and (out / "episode-000.mp4").is_file()
    assert "success 0.00 ± 0.00 over 1 episodes" in stdout or "success 1.00" in stdout
    # the closed-loop prediction error: each control step's latent (one frame per latent step here) against the
    # previous plan's first predicted step
    assert ep["prediction_error"] > 0 and res["summary"]["prediction_error"]["mean"] == ep["prediction_error"]
    assert ep["persistence_error"] > 0  # the pusher moved between control steps
    assert ep["prediction_fd"] > ep["prediction_error"] and ep["persistence_fd"] > 0  # an L2 over D, not a mean
    assert res["summary"]["prediction_fd"]["mean"] == ep["prediction_fd"]
    # the video: observation | goal | observed latent | the latent the previous plan predicted for that moment
    from thinkjepa_cache.formats.video import probe, read_frames

    n, _, h, w = probe(out / "episode-000.mp4")
    assert (n, h, w) == (3, 64, 4 * 64)
    video = read_frames(out / "episode-000.mp4", np.arange(n)).astype(int)
    for panel in (2, 3):  # patch colours, not a blank panel
        assert video[:, :, panel * 64:(panel + 1) * 64].std((1, 2, 3)).min() > 5
    assert not np.array_equal(video[:, :, 2 * 64:3 * 64], video[:, :, 3 * 64:])  # predicted is not the observed
    # the run's tracker (fit --tracker tensorboard) gets plan's summary and media, as eval's
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(pusher_run / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    assert acc.Scalars(f"plan-{solver}/success")[-1].value == ep["success"]
    assert acc.Scalars(f"plan-{solver}/final_distance")[-1].value == pytest.approx(ep["final_distance"], rel=1e-6)


def test_a_killed_plan_record_resumes_to_the_collection_an_uninterrupted_one_writes(tmp_path, monkeypatch):
    """plan --record stages each episode as it ends: killed after two of three episodes it leaves no
    collection (merge refuses it), a rerun with other options or another rendering is one line, and the rerun with the same ones
    plans only the third and writes the dataset and plan.json of a run that was never killed."""
    import pyarrow.parquet as pq

    from thinkjepa_cache.datasets.lerobot import LeRobotMeta
    from thinkjepa_cache.envs.merge import merge
    from thinkjepa_cache.formats.lerobot_writer import Episode, staged_file
    from thinkjepa_train.experiments import planning

    env, opts = make_env("thinkjepa/Pusher-v0"), SolverOptions(horizon=4, samples=8, iterations=1, elites=2)
    recorded = {"env": "thinkjepa/Pusher-v0", "env_kwargs": {}, "policy": "plan --baseline random"}

    def plan(name, seed=5):
        return plan_episodes(env, None, "cem", opts, 3, seed=seed, max_steps=6, execute=1, out=tmp_path / f"out-{name}",
                             video=False, record=tmp_path / name, recorded=recorded)

    whole = plan("whole")
    real, planned = planning.run_episode, []

    def killed_at_the_third(*args, **kwargs):
        if len(planned) == 2:
            raise KeyboardInterrupt
        planned.append(args[2])
        return real(*args, **kwargs)

    monkeypatch.setattr(planning, "run_episode", killed_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        plan("killed")
    assert planned == [5, 6] and not (tmp_path / "killed" / "collect.json").exists()
    with pytest.raises(UserError, match="not a collection"):
        merge(tmp_path / "m", [tmp_path / "whole", tmp_path / "killed"])
    with pytest.raises(UserError, match=r"--record .*killed: an unfinished recording made with other options \(seed=5\)"):
        plan("killed", seed=6)
    real_image = planning.image_of  # the same options, the env's camera mirrored in code: not resumed
    monkeypatch.setattr(planning, "image_of", lambda obs, e: real_image(obs, e)[:, ::-1].copy())
    with pytest.raises(UserError, match=r"killed: --env thinkjepa/Pusher-v0 renders episode 0's first frame \(seed 5\) differently"):
        plan("killed")
    monkeypatch.setattr(planning, "image_of", real_image)
    planned.clear()
    monkeypatch.setattr(planning, "run_episode", lambda *a, **k: planned.append(a[2]) or real(*a, **k))
    resumed = plan("killed")
    assert planned == [7]  # only the episode the kill left unplanned
    mine = lambda res: [{k: v for k, v in e.items() if k != "seconds_per_step"} for e in res["episodes"]]
    assert mine(resumed) == mine(whole) and json.loads((tmp_path / "out-killed" / "plan.json").read_text())["summary"]["episodes"] == 3
    assert LeRobotMeta(tmp_path / "killed").episodes == LeRobotMeta(tmp_path / "whole").episodes
    for a, b in zip(sorted((tmp_path / "whole" / "data").rglob("*.parquet")), sorted((tmp_path / "killed" / "data").rglob("*.parquet"))):
        assert pq.read_table(a).equals(pq.read_table(b))
    for e in range(3):
        x, y = Episode.load(staged_file(tmp_path / "whole", e)), Episode.load(staged_file(tmp_path / "killed", e))
        assert np.array_equal(x.frames, y.frames) and np.array_equal(x.action, y.action)
    assert json.loads((tmp_path / "killed" / "collect.json").read_text()) == json.loads((tmp_path / "whole" / "collect.json").read_text())
    with pytest.raises(UserError, match="holds a finished collection"):
        plan("killed")
    env.close()


def test_the_planners_own_episodes_are_recorded_as_a_collection_and_merge_with_its_data(pusher_run, tmp_path):
    """plan --record: each planned episode as collect records one (replaying its actions from its seed gives
    its states and frames), a collection merge joins with the run's own data, and the store built from the
    join records the env the planner ran in (a DAgger round's data, docs/planning.md)."""
    from thinkjepa_cache.cli import main as cache_main
    from thinkjepa_cache.datasets.lerobot import LeRobotMeta
    from thinkjepa_cache.envs.collect import image_of
    from thinkjepa_cache.formats.lerobot_writer import Episode, recorded_env, staged_file
    from thinkjepa_cache.store import Store

    rec, out = tmp_path / "rec", tmp_path / "plan"
    code, _, err = train("plan", "--run", pusher_run, "--episodes", 2, "--max-steps", 5, "--horizon", 8, "--samples", 8,
                         "--iterations", 2, "--elites", 2, "--models", "tiny", "--out", out, "--no-video", "--seed", 7,
                         "--record", rec)
    assert code == 0, err
    planned = json.loads((out / "plan.json").read_text())["episodes"]
    meta = LeRobotMeta(rec)
    assert [int(e["length"]) for e in meta.episodes] == [ep["steps"] for ep in planned]
    assert recorded_env(rec) == {"env": "thinkjepa/Pusher-v0", "env_kwargs": {}}
    env = make_env("thinkjepa/Pusher-v0")
    for k, ep in enumerate(planned):
        taped = Episode.load(staged_file(rec, k))
        obs, info = env.reset(seed=7 + k)
        assert np.array_equal(taped.frames[0], image_of(obs, env)) and np.array_equal(taped.state[0], info["state"])
        for t, a in enumerate(taped.action[:-1]):  # the recorded actions replayed: the recorded observations
            obs, _, _, _, info = env.step(a)
            assert np.array_equal(taped.frames[t + 1], image_of(obs, env)) and np.array_equal(taped.state[t + 1], info["state"])
        assert bool(taped.success.any()) == ep["success"] and taped.done[-1] and not taped.done[:-1].any()
    env.close()
    code, _, err = train("plan", "--baseline", "random", "--episodes", 1, "--out", tmp_path / "p2", "--record", rec)
    assert code == 2 and "--record" in err and "holds a finished collection" in err, err
    code, stdout, err = cli(cache_main, "merge", pusher_run.parent / "data", rec, "--out", tmp_path / "joined")
    assert code == 0, err
    assert LeRobotMeta(tmp_path / "joined").info["total_episodes"] == 8 + 2
    code, out_, err = cli(cache_main, "build", "--dataset", small_pipeline(tmp_path, "pusher", {"max_enc_tokens = 512": "max_enc_tokens = 256"}),
                          "--root", tmp_path / "joined", "--store", tmp_path / "j.zarr", "--no-progress", "--decode-workers", "0")
    assert code == 0, out_ + err
    assert Store.open(str(tmp_path / "j.zarr")).header.build["collection"] == {"env": "thinkjepa/Pusher-v0", "env_kwargs": {}}


def test_the_python_planner_acts_within_the_bounds(pusher_run):
    from thinkjepa_train.api import load_run

    run = load_run(pusher_run)
    planner = run.planner(low=[-1, -1], high=[1, 1], models="tiny", horizon=8, samples=8, iterations=1, elites=2,
                          execute=2, task="push the red box onto the green goal")
    env = make_env("thinkjepa/Pusher-v0")
    obs, info = env.reset(seed=0)
    actions = planner.act([obs], [], info["goal_image"])
    env.close()
    assert actions.shape == (2, 2) and np.abs(actions).max() <= 1.0
    # the cost is computed chunk by chunk (memory bounded by the chunk): a chunk of 3 gives the same costs
    cand = torch.rand((8, 8, 2), generator=torch.Generator().manual_seed(0)) * 2 - 1
    whole = planner.world.cost(cand)
    planner.world.chunk = 3
    assert torch.allclose(planner.world.cost(cand), whole, atol=1e-6)
    # the VLM and the context see only the observations given: a different history changes the plan's input
    first = planner.world.context["past"].clone()
    planner.act([obs, np.zeros_like(obs)], [actions[0]], info["goal_image"])
    assert not np.array_equal(first.numpy(), planner.world.context["past"].numpy())


def test_the_vlm_sees_the_goal_only_when_asked(pusher_run):
    """By default the VLM's input is only what has been observed: another goal image leaves its features
    as they were; with vlm_goal its last temporal patch shows the goal, so they change, and V-JEPA's
    context stays the observed frames' either way."""
    from thinkjepa_train.api import load_run

    run = load_run(pusher_run)
    env = make_env("thinkjepa/Pusher-v0")
    obs, info = env.reset(seed=0)
    _, other = env.reset(seed=5)
    env.close()
    goals = (info["goal_image"], other["goal_image"])
    assert not np.array_equal(*goals)
    contexts = {}
    for vlm_goal in (False, True):
        planner = run.planner(low=[-1, -1], high=[1, 1], models="tiny", horizon=4, samples=4, iterations=1, elites=2,
                              task="push the red box onto the green goal", vlm_goal=vlm_goal)
        for g, goal in enumerate(goals):
            planner.act([obs], [], goal)
            contexts[vlm_goal, g] = {k: v.clone() for k, v in planner.world.context.items() if torch.is_tensor(v)}
    vlm_keys = [k for k in contexts[False, 0] if k.startswith(("enc", "ar", "vision"))]
    assert vlm_keys, list(contexts[False, 0])
    for k in vlm_keys:
        assert torch.equal(contexts[False, 0][k], contexts[False, 1][k]), k  # the goal does not reach the VLM
    assert any(not torch.equal(contexts[True, 0][k], contexts[True, 1][k]) for k in vlm_keys)  # it does when asked
    assert any(not torch.equal(contexts[True, 0][k], contexts[False, 0][k]) for k in vlm_keys)
    for key in contexts:
        assert torch.equal(contexts[key]["past"], contexts[False, 0]["past"])  # V-JEPA: the observed frames only


def test_what_cannot_be_planned_is_one_line_before_any_work(pusher_run, tmp_path):
    from thinkjepa_train.data.synthetic import write_synthetic_store

    sys.path.insert(0, str(TESTS / "lerobot"))
    try:
        for env_id, needle in (("policies:thinkjepa-test/VectorEnv-v0", "neither its observations nor render() are RGB images"),
                               ("policies:thinkjepa-test/WideDotEnv-v0", "the env's actions are (3,), the run's 2 per frame"),
                               ("policies:thinkjepa-test/DotEnv-v0", "reset() gives no info['goal_image'] to plan toward")):
            code, _, err = train("plan", "--run", pusher_run, "--env", env_id, "--models", "tiny", "--out", tmp_path / "x",
                                 "--episodes", 1)
            assert code == 2 and needle in err and err.strip().count("\n") == 0, err
            assert not (tmp_path / "x").exists()
    finally:
        sys.path.remove(str(TESTS / "lerobot"))
    syn = write_synthetic_store(tmp_path / "syn.zarr")
    code, _, err = train("fit", "--store", syn, "--out", tmp_path / "contact", "--epochs", 1, "--dim", 32, "--depth", 1,
                         "--heads", 2, "--no-progress")
    assert code == 0, err
    code, _, err = train("plan", "--run", tmp_path / "contact", "--out", tmp_path / "y", "--episodes", 1)
    assert code == 2 and "planning needs an action-conditioned rollout run" in err, err
    code, _, err = train("plan", "--run", pusher_run, "--models", "tiny", "--horizon", 6, "--out", tmp_path / "z")
    assert code == 2 and "--horizon 6: the run predicts blocks of 4 frames" in err, err
    code, _, err = train("plan", "--baseline", "random", "--vlm-goal", "--out", tmp_path / "v")
    assert code == 2 and "--vlm-goal is an input of a run's VLM; give --run" in err, err
    # the store records the env its episodes were recorded in (collect.json): another env's kwargs are refused
    from thinkjepa_cache.store import Store

    store = json.loads((pusher_run / "config.json").read_text())["config"]["store"]
    assert Store.open(store).header.build["collection"] == {"env": "thinkjepa/Pusher-v0", "env_kwargs": {}}
    code, _, err = train("plan", "--run", pusher_run, "--models", "tiny", "--env-kwargs", '{"tolerance": 0.05}',
                         "--out", tmp_path / "w", "--episodes", 1)
    assert code == 2 and err.strip().count("\n") == 0, err
    assert "recorded with tolerance left at its default, this env has tolerance=0.05; plan with --env thinkjepa/Pusher-v0 --env-kwargs '{}'" in err
    assert not (tmp_path / "w").exists()


def test_toward_a_goal_some_random_steps_ahead_the_oracle_reaches_it(tmp_path):
    """plan --goal-steps: the goal is where the data policy takes the env (GoalAhead), and the oracle plans
    toward that goal, not the env's own: it reaches it, and plan.json says which goal it was."""
    out = tmp_path / "plan"
    code, _, err = train("plan", "--baseline", "oracle", "--goal-steps", 8, "--goal-policy", "push", "--episodes", 2,
                         "--seed", 100, "--max-steps", 20, "--horizon", 5, "--samples", 24, "--iterations", 2,
                         "--elites", 4, "--out", out, "--no-video")
    assert code == 0, err
    res = json.loads((out / "plan.json").read_text())
    assert res["goal"] == {"steps": 8, "policy": "push"}
    assert res["env"] == {"id": "thinkjepa/Pusher-v0", "kwargs": {}}  # where it planned: plan --env, --env-kwargs
    assert all(e["success"] and e["final_distance"] < 0.03 for e in res["episodes"]), res["episodes"]
    assert all(e["true"][0] > 0.03 for e in res["episodes"])  # the goal was not where the episode began
    code, _, err = train("plan", "--baseline", "random", "--goal-steps", 4, "--goal-policy", "pushh", "--out", tmp_path / "x")
    assert code == 2 and "pushh" in err and err.strip().count("\n") == 0, err


@pytest.mark.skipif(importlib.util.find_spec("gym_pusht") is None, reason="the test extra installs gym-pusht")
def test_a_second_env_of_another_kind_collects_builds_fits_and_plans_through_the_cli(tmp_path, tiny_models):
    """PushT (gym-pusht through envs/pusht.py: 96x96 frames, absolute positions in [0, 512]^2 as actions):
    collect -> build -> fit -> plan, each from the CLI, the env's own goal and one --goal-steps ahead."""
    from thinkjepa_cache.cli import main as cache_main

    code, _, err = cli(cache_main, "collect", "--env", "thinkjepa/PushT-v0", "--episodes", 3, "--max-steps", 16,
                       "--action-repeat", 2, "--out", tmp_path / "data")
    assert code == 0, err
    code, out, err = cli(cache_main, "build", "--dataset", small_pipeline(tmp_path, "pusht", {}), "--root", tmp_path / "data",
                         "--store", tmp_path / "s.zarr", "--no-progress", "--decode-workers", "0")
    assert code == 0, out + err
    code, _, err = train("fit", "--store", tmp_path / "s.zarr", "--out", tmp_path / "run", "--epochs", 1, "--dim", 32,
                         "--depth", 1, "--heads", 2, "--conditioning", "none", "--standardise-actions", "--no-progress")
    assert code == 0, err
    for goal in ([], ["--goal-steps", "4"]):
        out = tmp_path / f"plan{len(goal)}"
        code, _, err = train("plan", "--run", tmp_path / "run", "--env", "thinkjepa/PushT-v0", "--models", "tiny",
                             "--episodes", 1, "--max-steps", 2, "--samples", 8, "--iterations", 1, "--elites", 2,
                             "--out", out, "--no-video", *goal)
        assert code == 0, err
        ep = json.loads((out / "plan.json").read_text())["episodes"][0]
        assert ep["steps"] == 2 and len(ep["true"]) == 3 and np.isfinite(ep["true"]).all()  # the T's pose error, px
        assert ep["prediction_error"] > 0


PLAN_GRID = """
[grid]
title = "planning test grid"
seeds = [0]
metrics = ["success@cem", "final_distance@cem", "final_distance@random", "prediction_error@cem", "prediction_fd@cem"]

[base]
epochs = 1
dim = 32
depth = 1
heads = 2

[plan]
solvers = ["cem", "random"]
episodes = 1
max_steps = 2
horizon = 4
samples = 4
iterations = 1
elites = 2
models = "tiny"

[rows.none]
conditioning = "none"

[rows.film]
label = "film"
"""


def test_a_planning_grid_runs_fit_then_plan_per_cell_and_tables_it(pusher_run, tmp_path):
    """solver x conditioning x seeds: `grid run` fits each row and plans with each solver on the same seeded
    episodes; `grid table` reads <metric>@<solver> like the paper's tables; an edited [plan] is refused."""
    grid = tmp_path / "plan.toml"
    grid.write_text(PLAN_GRID)
    store = pusher_run.parent / "s.zarr"
    code, out, err = train("grid", "run", grid, "--store", store, "--out", tmp_path / "g")
    assert code == 0, out + err
    records = {r: json.loads((tmp_path / "g" / "runs" / r / "seed0" / "result.json").read_text()) for r in ("none", "film")}
    for row, rec in records.items():
        plan = json.loads((tmp_path / "g" / "runs" / row / "seed0" / "plan-cem" / "plan.json").read_text())
        assert rec["metrics"]["final_distance@cem"] == plan["summary"]["final_distance"]["mean"]
        assert rec["metrics"]["prediction_error@cem"] > 0 and rec["plan"]["solvers"] == ["cem", "random"]
        assert rec["metrics"]["prediction_fd@cem"] == plan["summary"]["prediction_fd"]["mean"]
    # the random baseline acts on the same seeded episodes for every row: the same distance
    assert records["none"]["metrics"]["final_distance@random"] == records["film"]["metrics"]["final_distance@random"]
    code, out, err = train("grid", "table", tmp_path / "g")
    assert code == 0, err
    table = (tmp_path / "g" / "table.md").read_text()
    assert "success@cem ↑" in table and "final_distance@cem ↓" in table and "prediction_fd@cem ↓" in table and "film" in table
    grid.write_text(PLAN_GRID.replace("episodes = 1", "episodes = 2"))
    code, _, err = train("grid", "run", grid, "--store", store, "--out", tmp_path / "g")
    assert code == 2 and "was planned with another [plan] than the grid's now" in err, err
    syn_grid = tmp_path / "syn.toml"
    syn_grid.write_text(PLAN_GRID)
    from thinkjepa_train.data.synthetic import write_synthetic_store

    code, _, err = train("grid", "run", syn_grid, "--store", write_synthetic_store(tmp_path / "syn.zarr"), "--out", tmp_path / "h")
    assert code == 2 and "[plan] needs an action-conditioned rollout store built from a LeRobot dataset" in err, err
