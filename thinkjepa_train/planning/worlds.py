"""What a planner searches with: a trained rollout run in latent space, or the environment's own simulator.

Both take the observation history and the goal (`observe`), then score candidate action sequences
[N, H, A] (`cost`, lower is better), in chunks so memory stays bounded whatever N is."""

from __future__ import annotations

import copy
import json
import time

import numpy as np
import torch

from thinkjepa_cache.build.in_memory import check_encodable, drop, encode_clips
from thinkjepa_cache.build.new_videos import recorded_models
from thinkjepa_cache.datasets.sampling import sample_clip
from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.store import Store

from ..data.samples import SampleDataset, StoreData
from ..models.kinds import uses_vlm
from ..training.compute import autocast
from .options import COST

CHUNK = 256  # candidates per predictor call: memory grows with this, not with --samples
GOAL_PROMPT = " The last two frames show the goal."  # --vlm-goal: what the VLM is told about them


def l1_cost(pred: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """V-JEPA 2-AC's cost: mean absolute difference over tokens and dims. [N, P, D], [P, D] -> [N]."""
    return (pred - goal).abs().mean((1, 2))


def l2_cost(pred: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    return (pred - goal).pow(2).mean((1, 2)).sqrt()


DISTANCES = {"l1": l1_cost, "l2": l2_cost}
# l1 | l2: the last predicted latent's distance to the goal; l1-all | l2-all: the mean over every predicted
# step (eb_jepa measured 97% success against 89% with the last state alone)
COSTS = [*DISTANCES, *(f"{d}-all" for d in DISTANCES)]


def check_horizon(horizon: int, layout, flag: str = "--horizon") -> None:
    """A planned horizon is whole rollout blocks of the run's layout (future_steps x frames_per_step frames)."""
    block = layout.future_steps * layout.frames_per_step
    if horizon % block:
        raise UserError(f"{flag} {horizon}: the run predicts blocks of {block} frames; give a multiple of it")


def check_recorded_env(env, recorded: dict | None, where) -> None:
    """The env planned in is the one the run's episodes were recorded in: the same id and keyword arguments
    (render_mode aside; a kwarg left out counts as its registered default), where the run's store records
    them (built from a `collect`ed dataset); a frame-skip-5 run planned at 10 Hz would otherwise run."""
    spec = env.spec  # the made env's id and kwargs, through wrappers
    if recorded is None or spec is None:
        return
    import gymnasium as gym  # lazy: only a run whose store records its env checks against gymnasium's registry

    flags = f"--env {recorded['env']} --env-kwargs '{json.dumps(recorded['env_kwargs'])}'"
    if spec.id != recorded["env"].split(":")[-1]:  # "module:id" (gymnasium imports the module first) is that id
        raise UserError(f"{where}: its episodes were recorded in {recorded['env']}, not {spec.id}; plan with {flags}")
    def given(kwargs: dict) -> dict:  # render_mode is how frames are drawn, not what a step is
        return {k: v for k, v in (kwargs or {}).items() if k != "render_mode"}

    defaults = given(gym.spec(spec.id).kwargs)
    want, have = {**defaults, **given(recorded["env_kwargs"])}, {**defaults, **given(spec.kwargs)}
    diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
    if diff:
        def said(d: dict) -> str:
            return ", ".join(f"{k}={d[k]!r}" if k in d else f"{k} left at its default" for k in diff)

        raise UserError(f"{where}: its episodes were recorded with {said(want)}, this env has {said(have)}; plan with {flags}")


class LatentWorld:
    """A trained rollout run: the observed block and the goal encoded by stage one's encoders (the run's
    store's protocol), candidates rolled out by the predictor, scored by latent distance to the goal."""

    latent = True

    def __init__(self, run, models: str | None = None, cost: str = COST, chunk: int = CHUNK, vlm_goal: bool = False):
        if not (run.data.task.blockwise and run.data.layout.action_dim):  # predicts latents from actions, block by block
            raise UserError(f"{run.path}: a {run.data.task.name} run; planning needs an action-conditioned rollout run "
                            "(fit --task rollout on a store with targets/actions)")
        if cost not in COSTS:
            raise UserError(f"--cost must be one of {', '.join(COSTS)}, got {cost!r}")
        if vlm_goal and not uses_vlm(run.config):
            raise UserError(f"--vlm-goal: {run.path} is a conditioning {run.config.conditioning!r} run, which reads no VLM features")
        self.run, self.cost_fn, self.chunk, self.vlm_goal = run, DISTANCES[cost.removesuffix("-all")], chunk, vlm_goal
        self.every_step = cost.endswith("-all")
        self.reads_vlm = uses_vlm(run.config)  # a run that reads no VLM features plans without running the VLM
        self.pipe = run.data.header.pipeline
        check_encodable(self.pipe, run.path)
        lay = run.data.layout
        self.tp, self.tf, self.f = lay.past_steps, lay.future_steps, lay.frames_per_step
        self.action_dim = lay.action_dim // self.f  # per frame
        self.window = self.pipe.sampling.past_frames + self.pipe.sampling.future_frames
        self.model_choice = models  # the encoders are loaded at the first observation, after the env's checks
        self.models = None
        self.fps = int(round(float(Store.open(run.data.path).read("meta/fps", 0))))  # the dataset's frame rate
        self.task_text = ""  # the episode's task string for the VLM prompt (the env's, set by check_env)
        self.context: dict | None = None
        self.prefix = None  # the predictor's Prefix of the candidates' shared context steps (observe)
        self.goal, self.goal_key = None, None  # the goal's latent at its last context step [P, D], and its image's key
        self.timings: dict[str, float] = {}
        self.record = False  # keep `trace` (plan's episodes do; a user's endless loop does not)
        self.trace: list[dict] = []  # per control step: the observed latent and the chosen plan's predicted ones

    def begin(self) -> None:
        """A new episode: timings and the latent trace start empty."""
        self.timings, self.trace = {}, []

    def check_env(self, env) -> None:
        from thinkjepa_cache.envs.collect import env_task  # lazy: brings av, pyarrow

        self.task_text = env_task(env)  # the instruction collect recorded with the episodes (the VLM's prompt)
        shape = env.action_space.shape
        if len(shape) != 1 or shape[0] != self.action_dim:
            raise UserError(f"the env's actions are {tuple(shape)}, the run's {self.action_dim} per frame "
                            f"({self.run.path}); plan in the env the run's data came from")
        check_recorded_env(env, self.run.data.header.build.get("collection"), self.run.path)

    def check_horizon(self, horizon: int) -> None:
        check_horizon(horizon, self.run.data.layout)

    def _encode(self, clips: list[np.ndarray], actions: list[np.ndarray], vlm_from: list[int] | None = None) -> list[dict]:
        """Items of clips encoded in memory as the run's store was built (build/in_memory.py), read back by
        the training reader; `vlm_from[k]`: the clip whose VLM features item k reads."""
        task = self.task_text + (GOAL_PROMPT if self.vlm_goal else "")
        loc = encode_clips(self.pipe, self.models, clips, actions, self.fps, task, vlm=self.reads_vlm)
        try:
            cfg = copy.copy(self.run.config)
            cfg.store = loc
            data = StoreData(cfg)
            if data.layout.to_dict() != self.run.data.layout.to_dict():
                raise AssertionError("the observation store's layout differs from the run's")
            idx = data.indices("all")
            ds = SampleDataset(data, idx, vlm_from=None if vlm_from is None else idx[np.asarray(vlm_from)])
            return [ds[k] for k in range(len(vlm_from or clips))]
        finally:
            drop(loc)

    def observe(self, frames: list[np.ndarray], actions: list[np.ndarray], goal_image: np.ndarray) -> None:
        """frames: every observation so far (the last is the current one); actions: those executed so far."""
        if self.models is None:  # loaded once, outside the encode timing
            self.models = recorded_models(self.run.data.header, self.model_choice, str(self.run.device), "plan")
        t0 = time.perf_counter()
        need = self.pipe.sampling.past_frames
        seen = list(frames[-need:])
        seen = [seen[0]] * (need - len(seen)) + seen  # the episode's start held still before it began
        done = [np.asarray(a, np.float32) for a in actions[-(need - 1):]] if need > 1 else []
        done = [np.zeros(self.action_dim, np.float32)] * (need - 1 - len(done)) + done
        filler = [seen[-1]] * (self.window - need)  # the future window is never seen: the last frame held
        clip = np.stack(seen + filler)
        pad = np.zeros((self.window, self.action_dim), np.float32)
        key = hash(np.ascontiguousarray(goal_image).tobytes())
        if self.goal_key != key:  # the goal is encoded once per episode (once per goal image), not per step
            self.goal = self._encode([np.stack([goal_image] * self.window)], [pad])[0]["past"][-1].float()  # [P, D]
            self.goal_key = key
        if self.vlm_goal:  # the VLM's last temporal patch (its last two sampled frames) shows the goal; V-JEPA's clip does not
            shown = clip.copy()
            shown[sample_clip(self.window, self.pipe.sampling).vlm[-2:]] = goal_image
            obs_item = self._encode([clip, shown], [pad, pad], vlm_from=[1])[0]
        else:
            obs_item = self._encode([clip], [pad])[0]
        self.context = {k: v.float() if v.is_floating_point() else v  # stored bf16 -> float32, as to_device does
                        for k, v in obs_item.items() if k not in ("future", "actions", "index")}
        self.executed = torch.from_numpy(np.stack(done)) if done else torch.zeros(0, self.action_dim)  # [tp*f - 1, A]
        with torch.no_grad(), autocast(self.run.device, self.run.config):  # every candidate's first tp - 1 steps:
            self.prefix = self.run.model.shared_prefix(self._batch(torch.zeros(1, self.f, self.action_dim)), self.tp - 1)
        if self.record:
            self.trace.append({"observed": self.context["past"][-1].numpy()})  # [P, D]
        self.timings["encode"] = self.timings.get("encode", 0.0) + time.perf_counter() - t0

    def _batch(self, cand: torch.Tensor) -> dict:
        n = cand.shape[0]
        pad = cand[:, -1:]  # the action at the last predicted frame: an input the prediction cannot depend on
        acts = torch.cat([self.executed.to(cand.dtype).expand(n, -1, -1), cand, pad], dim=1)  # [N, tp*f + H, A]
        acts = acts.reshape(n, -1, self.f * self.action_dim)  # [N, steps, f*A]
        b = {k: v.expand(n, *v.shape) if torch.is_tensor(v) else v for k, v in self.context.items()}
        dev = self.run.device
        return {**{k: v.to(dev) for k, v in b.items()}, "actions": acts.to(dev)}

    def predict(self, cand: torch.Tensor) -> torch.Tensor:
        """The predicted latents [N, H/f, P, D] of candidate sequences [N, H, A] (at most one chunk's worth)."""
        model = self.run.model
        blocks = cand.shape[1] // (self.tf * self.f)
        with autocast(self.run.device, self.run.config):
            return model.recursive(self._batch(cand), blocks, self.prefix)["future_hat"].float()  # grad for gd

    def cost(self, cand: torch.Tensor) -> torch.Tensor:
        """Each candidate's distance to the goal [N], chunk by chunk: only one chunk's latents are ever held."""
        t0 = time.perf_counter()
        out = []
        for lo in range(0, cand.shape[0], self.chunk):
            pred = self.predict(cand[lo:lo + self.chunk])  # [n, S, P, D]
            goal = self.goal.to(pred.device)
            if self.every_step:  # the mean over the predicted steps of each one's distance to the goal
                n, s = pred.shape[:2]
                out.append(self.cost_fn(pred.reshape(n * s, *pred.shape[2:]), goal).reshape(n, s).mean(1).cpu())
            else:
                out.append(self.cost_fn(pred[:, -1], goal).cpu())
        self.timings["predictor"] = self.timings.get("predictor", 0.0) + time.perf_counter() - t0
        return torch.cat(out)

    def chose(self, plan: torch.Tensor) -> None:
        """Record the chosen plan's predicted latents [S, P, D] beside this control step's observed one."""
        if not self.record:
            return
        with torch.no_grad():
            self.trace[-1]["predicted"] = self.predict(plan[None].detach())[0].cpu().numpy()

    def distance(self) -> float:
        """The current observation's latent distance to the goal (the cost at no action)."""
        return float(self.cost_fn(self.context["past"][-1:].float(), self.goal)[0])


class OracleWorld:
    """The environment's own simulator as the model: checks the MPC loop apart from learning. Any env with
    `get_state` / `set_state` (on it or a wrapper: envs/goal_image.py gives them to one from outside) and a
    true distance to its goal; each candidate is replayed from the snapshot with the env's `advance(a)`
    (a step without rendering) where it has one, else its own `step`. Cost: the distance to the goal after
    the sequence, plus a small pull of the agent toward the object (`push_state()`, where the env has it),
    so sequences that do not touch it still rank."""

    latent = False

    def __init__(self, env):
        u = env.unwrapped
        try:
            self.get_state, self.set_state = env.get_wrapper_attr("get_state"), env.get_wrapper_attr("set_state")
        except AttributeError:
            raise UserError("--baseline oracle needs an env with get_state() and set_state(), on it or a wrapper "
                            "(envs/goal_image.py; docs/planning.md, \"An env to plan in\")") from None
        try:  # a goal of a wrapper's (GoalImage, GoalAhead: --goal-steps) is measured by the wrapper, not the env's own goal
            self.goal_distance = env.get_wrapper_attr("distance_now")
        except AttributeError:
            if not hasattr(u, "goal_distance_now"):
                raise UserError("--baseline oracle needs the true distance to the goal: goal_distance_now() on the "
                                "env, or a GoalImage wrapper with a distance (envs/goal_image.py)") from None
            self.goal_distance = u.goal_distance_now
        self.advance = u.advance if hasattr(u, "advance") else u.step
        try:
            self.push_state = env.get_wrapper_attr("push_state")
        except AttributeError:
            self.push_state = None
        self.timings, self.trace = {}, []

    def begin(self) -> None:
        self.timings = {}

    def chose(self, plan: torch.Tensor) -> None:
        return None

    def check_env(self, env) -> None:
        return None

    def check_horizon(self, horizon: int) -> None:
        return None

    def observe(self, frames, actions, goal_image) -> None:
        self.snapshot = self.get_state()

    def pull(self) -> float:
        if self.push_state is None:
            return 0.0
        s = self.push_state()
        return 0.1 * float(np.hypot(*(np.asarray(s["agent"]) - np.asarray(s["object"]))))

    def cost(self, cand: torch.Tensor) -> torch.Tensor:
        t0 = time.perf_counter()
        out = []
        for seq in cand.detach().cpu().numpy():
            self.set_state(self.snapshot)
            for a in seq:
                self.advance(a)
            out.append(self.goal_distance() + self.pull())
        self.set_state(self.snapshot)
        self.timings["predictor"] = self.timings.get("predictor", 0.0) + time.perf_counter() - t0
        return torch.tensor(out)

    def distance(self) -> float:
        return self.goal_distance()
