"""Stage-one store -> training batches: lazy per-sample reads, split selection, shard-aware shuffling.

Only the per-sample latents and VLM states are read lazily; the small per-sample arrays (lengths,
token ids, targets, splits) are loaded once. FiLM, adaLN and the VLM-only head need only the masked
token mean of each VLM layer (a bias-free linear map of a mean is the mean of the mapped tokens), so
the data path hands them [L, Dc] means; cross-attention gets the tokens and their mask.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from thinkjepa_cache.errors import UserError
from thinkjepa_cache.store import Store, fingerprint

from .config import PREDICTOR_MODELS, TrainConfig
from .layout import Layout


def resolve_task(cfg: TrainConfig, store: Store) -> str:
    if cfg.task:
        return cfg.task
    stored = store.attrs.get("task", "")  # every store records its pipeline's task
    if stored not in ("contact", "trajectory", "rollout"):
        raise UserError(f"{store.path}: cannot tell the task from the store (dataset {store.attrs.get('dataset')!r}); pass --task")
    return stored


def uses_vlm(cfg: TrainConfig) -> bool:
    return cfg.model == "vlm-mlp" or (cfg.model in PREDICTOR_MODELS and cfg.conditioning != "none")


def required_arrays(cfg: TrainConfig, task: str) -> list[str]:
    """The store arrays this task, model and conditioning read; checked before training starts."""
    need = ["vjepa/past", "vjepa/future", "done", "meta/split", "meta/sample_id", "frames/past"]
    if uses_vlm(cfg):
        for s in cfg.sources:
            need += [f"vlm/{s}"] if s == "vision" else [f"vlm/{s}", f"vlm/{s}_len", f"vlm/{s}_ids"]
    need += {"contact": ["targets/contact"], "trajectory": [trajectory_array(cfg)], "rollout": ["targets/actions"]}[task]
    return need


def trajectory_array(cfg: TrainConfig) -> str:
    """The trajectory target: each frame's camera frame (default, the paper's quantity) or the world frame."""
    return "targets/trajectory_camera" if cfg.traj_frame == "camera" else "targets/trajectory"


def select_layers(spec: str, stored: list[int]) -> list[int]:
    """Indices into the store's layer axis for all | last | mid | '0,12,27'."""
    if spec == "all":
        return list(range(len(stored)))
    if spec == "last":
        return [len(stored) - 1]
    if spec == "mid":
        return [len(stored) // 2]
    wanted = [int(x) for x in spec.split(",")]
    missing = [l for l in wanted if l not in stored]
    if missing:
        raise UserError(f"--layers {spec}: layers {missing} are not in the store (it holds {stored})")
    return [stored.index(l) for l in wanted]


def think_ids(store: Store, pair: bool = False) -> list[int]:
    """The <think>/</think> ids from the store's special_ids attribute (pair: both, in that order)."""
    ids = (store.attrs.get("special_ids") or {}).get("think")
    if not ids or (pair and len(ids) != 2):
        raise UserError(f"{store.path}: the store does not record the <think> and </think> token ids; "
                        "pass --drop-tokens as ids")
    return [int(i) for i in ids]


def thinking_span(enc_ids: np.ndarray, enc_n: int, ar_ids: np.ndarray, ar_n: int, open_id: int, close_id: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per stream, True for tokens inside a thinking span, markers included. The two streams are read as
    one sequence (prompt, then generated tokens): the Thinking chat template opens <think> at the end of
    the prompt, so generation starts inside the span and leaves it at </think>."""
    inside = False
    masks = []
    for ids, n in ((enc_ids, enc_n), (ar_ids, ar_n)):
        m = np.zeros(len(ids), bool)
        for k in range(n):
            if ids[k] == open_id:
                inside = True
            m[k] = inside or ids[k] == close_id
            if ids[k] == close_id:
                inside = False
        masks.append(m)
    return masks[0], masks[1]


def drop_ids(spec: str, store: Store) -> list[int]:
    if spec in ("", "think-span"):
        return []
    if spec == "think":
        return think_ids(store)
    return [int(x) for x in spec.split(",")]


class StoreData:
    """One store opened for training: checks, layout, split indices and the small arrays in memory."""

    def __init__(self, cfg: TrainConfig):
        self.path = Path(cfg.store)
        store = Store.open(self.path)
        self.cfg, self.task = cfg, resolve_task(cfg, store)
        missing = [a for a in required_arrays(cfg, self.task) if not store.has(a)]
        if "vlm/vision" in missing:
            raise UserError(f"{self.path}: --sources vision needs vlm/vision, which this store lacks; "
                            "rebuild it with vlm.keep_vision = true in the pipeline")
        if missing == ["targets/trajectory_camera"] and store.has("targets/trajectory"):
            raise UserError(f"{self.path}: the store has world-frame trajectories only (built before camera-frame "
                            "targets); rebuild it for the paper's camera-frame metrics, or pass --traj-frame world")
        if missing:
            raise UserError(f"{self.path}: task {self.task!r} with model {cfg.model!r} needs arrays {missing}, "
                            f"which this store lacks; rebuild it with a pipeline for this task")
        bad = store.integrity_problems([a for a in required_arrays(cfg, self.task) if a.startswith(("vjepa/", "vlm/"))
                                        and not a.endswith(("_len", "_ids"))])
        if bad:
            raise UserError(f"{self.path}: {bad[0]}{f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''}; "
                            "run `thinkjepa-cache verify` and rebuild the store")
        self.attrs = store.attrs
        self.fingerprint = {"path": str(self.path), "created": self.attrs.get("created"),
                            "build": fingerprint(self.attrs.get("build", {}))}
        self.done = store.done_mask()
        self.split = np.array(store.array("meta/split")[:].tolist(), dtype=str)
        self.sample_id = np.array(store.array("meta/sample_id")[:].tolist(), dtype=str)
        self.shard_samples = store.shard_samples
        past, fut = store.array("vjepa/past"), store.array("vjepa/future")
        tp_all, p, d = past.shape[1], past.shape[2], past.shape[3]
        tf_all = fut.shape[1]
        fps = store.array("frames/past").shape[1] // tp_all
        tp = cfg.past_steps or tp_all
        tf = cfg.future_steps or (tp if self.task == "rollout" else tf_all)  # rollout: blocks as long as the context
        if tp > tp_all or tf > tf_all:
            raise UserError(f"--past-steps {tp} / --future-steps {tf}: the store holds {tp_all} past and {tf_all} future steps")
        if self.task == "rollout" and tf_all % tf:
            raise UserError(f"--future-steps {tf}: rollout blocks must divide the store's {tf_all} future steps")
        g = int(round(p ** 0.5))
        if g * g != p:
            raise UserError(f"{self.path}: {p} patches per step is not a square grid")
        self.layer_index: list[int] = []
        self.drop: list[int] = []
        self.span: list[int] = []  # [<think>, </think>] ids with --drop-tokens think-span
        dc = s_enc = s_ar = 0
        stored_layers = list(self.attrs.get("layers", []))
        vision = cfg.sources == ["vision"]
        if uses_vlm(cfg) and not vision:
            self.layer_index = select_layers(cfg.layers, stored_layers)
            self.drop = drop_ids(cfg.drop_tokens, store)
            if cfg.drop_tokens == "think-span":
                self.span = think_ids(store, pair=True)
            dc = store.array(f"vlm/{cfg.sources[0]}").shape[-1]
            s_enc = store.array("vlm/enc").shape[2] if "enc" in cfg.sources else 0
            s_ar = store.array("vlm/ar").shape[2] if "ar" in cfg.sources else 0
        elif uses_vlm(cfg):  # one level of vision-tower tokens [S_vis, Dc]
            dc, s_enc = store.array("vlm/vision").shape[-1], store.array("vlm/vision").shape[1]
        self.small: dict[str, np.ndarray] = {}
        # token ids of the streams guidance reads; both streams with think-span, which is found across them
        streams = [] if not uses_vlm(cfg) or vision else ["enc", "ar"] if self.span else cfg.sources
        for s in streams:
            self.small[f"{s}_len"] = np.asarray(store.array(f"vlm/{s}_len")[:])
            self.small[f"{s}_ids"] = np.asarray(store.array(f"vlm/{s}_ids")[:])
        joints = action_dim = 0
        if self.task == "contact":
            self.small["contact"] = np.asarray(store.array("targets/contact")[:], dtype=np.float32)
        if store.has("targets/trajectory"):
            traj = store.array("targets/trajectory")
            if traj.shape[1] != (tp_all + tf_all) * fps:
                raise UserError(f"{self.path}: targets/trajectory has {traj.shape[1]} frames, expected past + future "
                                f"= {(tp_all + tf_all) * fps}")
            joints = traj.shape[2]
        if store.has("targets/actions"):
            action_dim = store.array("targets/actions").shape[-1] * fps
        self.layout = Layout(tp, tf, tf_all, p, (g, g), d, fps, tuple(stored_layers[i] for i in self.layer_index), dc,
                             s_enc, s_ar, joints, action_dim if self.task == "rollout" else 0)
        self.tp_all = tp_all
        self.has_valid = store.has("targets/trajectory_valid")

    def indices(self, split: str) -> np.ndarray:
        """Committed samples of one split, in store order."""
        if split == "all":
            idx = np.flatnonzero(self.done)
        else:
            idx = np.flatnonzero(self.done & (self.split == split))
        if len(idx) == 0:
            have = sorted(set(self.split[self.done].tolist()))
            raise UserError(f"{self.path}: no committed samples in split {split!r} (the store has {have})")
        return idx

    def dataset(self, split: str, full_future: bool = False, permute_vlm: int | None = None) -> "SampleDataset":
        """The split as a Dataset; `permute_vlm` (a seed) gives every sample the VLM features of another
        sample of the split (a random cyclic derangement), the control for the guidance gain."""
        idx = self.indices(split)
        vlm_from = None
        if permute_vlm is not None:
            if len(idx) < 2:
                raise UserError(f"split {split!r} has {len(idx)} sample: permuting VLM features needs at least 2")
            cycle = np.random.default_rng([permute_vlm, len(idx)]).permutation(len(idx))
            vlm_from = np.empty_like(idx)
            vlm_from[cycle] = idx[np.roll(cycle, -1)]  # position cycle[k] reads sample cycle[k+1]: no fixed point
        return SampleDataset(self, idx, full_future, vlm_from)


class SampleDataset(Dataset):
    """One sample per item as float32 tensors; the store is opened lazily in each worker process."""

    def __init__(self, data: StoreData, indices: np.ndarray, full_future: bool = False,
                 vlm_from: np.ndarray | None = None):
        self.path, self.cfg, self.task, self.layout = data.path, data.cfg, data.task, data.layout
        self.indices = indices
        self.vlm_from = vlm_from  # per position: the sample whose VLM features it reads (None = its own)
        self.small, self.layer_index, self.drop, self.span = data.small, data.layer_index, data.drop, data.span
        self.tp_all, self.shard_samples = data.tp_all, data.shard_samples
        self.full_future = full_future  # rollout evaluation reads every stored future step
        self._store: Store | None = None
        self._shard: dict[str, tuple[int, np.ndarray]] = {}  # per array: (shard, its decoded rows)
        self.has_valid = data.has_valid

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def store(self) -> Store:
        if self._store is None:
            self._store = Store.open(self.path)
        return self._store

    def row(self, name: str, i: int) -> np.ndarray:
        """Sample i of one array as floats. The shard holding it is read whole and kept until the next
        shard is asked for: the shard-aware sampler visits a shard's samples together, so each shard
        is read once per epoch in one call instead of one call per sample."""
        sh = i // self.shard_samples
        cached = self._shard.get(name)
        if cached is None or cached[0] != sh:
            lo = sh * self.shard_samples
            cached = (sh, self.store.read(name, slice(lo, lo + self.shard_samples)))
            self._shard[name] = cached
        return cached[1][i - sh * self.shard_samples]

    def spans(self, i: int) -> dict[str, np.ndarray]:
        """Per stream, the tokens of sample i inside a thinking span (--drop-tokens think-span)."""
        sm = self.small
        enc, ar = thinking_span(sm["enc_ids"][i], int(sm["enc_len"][i]), sm["ar_ids"][i], int(sm["ar_len"][i]), *self.span)
        return {"enc": enc, "ar": ar}

    def vlm(self, i: int, stream: str, span: np.ndarray | None = None) -> dict[str, torch.Tensor]:
        """Masked per-layer token means [L, Dc] (or tokens [L, S, Dc] and mask [S] for xattn); the vision
        stream is one level of every vision-tower token. `span`: tokens to leave out (think-span)."""
        if stream == "vision":
            states = torch.from_numpy(self.row("vlm/vision", i))[None]  # [1, S_vis, Dc]
            return self._reduce(stream, states, torch.ones(states.shape[1], dtype=torch.bool))
        n = int(self.small[f"{stream}_len"][i])
        ids = self.small[f"{stream}_ids"][i]
        keep = np.arange(len(ids)) < n
        if stream == "enc" and self.cfg.enc_tokens:
            keep &= np.arange(len(ids)) < self.cfg.enc_tokens  # --enc-tokens N: the first N prefill tokens
        if self.drop:
            keep &= ~np.isin(ids, self.drop)
        if span is not None:
            keep &= ~span
        states = torch.from_numpy(self.row(f"vlm/{stream}", i)[self.layer_index])  # [L, S, Dc]
        return self._reduce(stream, states, torch.from_numpy(keep))

    def _reduce(self, stream: str, states: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """Tokens and mask for xattn (tokens left out are hard-zeroed, not only masked), else the masked
        mean per level [L, Dc]."""
        w = mask.to(states.dtype)
        if self.cfg.conditioning == "xattn" and self.cfg.model in PREDICTOR_MODELS:
            return {f"{stream}_tok": states * w[None, :, None], f"{stream}_mask": mask}
        mean = (states * w[None, :, None]).sum(1) / w.sum().clamp(min=1.0)  # [L, Dc]
        return {f"{stream}_mean": mean}

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        i = int(self.indices[k])
        lay = self.layout
        tp, tf = lay.past_steps, (lay.stored_future_steps if self.full_future else lay.future_steps)
        item: dict[str, torch.Tensor] = {"index": torch.tensor(i)}
        item["past"] = torch.from_numpy(self.row("vjepa/past", i)[self.tp_all - tp:])  # [tp, P, D]
        item["future"] = torch.from_numpy(self.row("vjepa/future", i)[:tf])  # [tf, P, D]
        if uses_vlm(self.cfg):
            j = i if self.vlm_from is None else int(self.vlm_from[k])
            spans = self.spans(j) if self.span else {}
            for s in self.cfg.sources:
                item.update(self.vlm(j, s, spans.get(s)))
        f = lay.frames_per_step
        lo, hi = (self.tp_all - tp) * f, (self.tp_all + tf) * f  # dense frames of this window
        if self.task == "contact":
            item["contact"] = torch.tensor(self.small["contact"][i])
        if self.task == "trajectory":
            traj = np.asarray(self.row(trajectory_array(self.cfg), i), np.float32)  # [Tp+Tf frames, J, 3]
            item["traj_past"] = torch.from_numpy(traj[lo:self.tp_all * f])
            item["traj"] = torch.from_numpy(traj[self.tp_all * f:hi])
            valid = (np.asarray(self.row("targets/trajectory_valid", i), bool) if self.has_valid
                     else np.isfinite(traj).all(-1))
            item["traj_valid"] = torch.from_numpy(valid[self.tp_all * f:hi])
            item["traj"] = torch.nan_to_num(item["traj"])
        if self.task == "rollout":
            act = np.asarray(self.row("targets/actions", i), np.float32)[lo:hi]  # [frames, A]
            item["actions"] = torch.from_numpy(act.reshape(tp + tf, -1))  # [tp+tf steps, f*A]
        return item


class ShardShuffleSampler(Sampler[int]):
    """Shuffles shard order, then samples within each shard, seeded by (seed, epoch); rank-sliced for DDP.

    Consecutive reads stay within one shard file, and each epoch's order depends only on the seed and
    the epoch, so a resumed run sees the same batches (`start` skips those already trained on).
    """

    def __init__(self, positions_shards: np.ndarray, seed: int, shuffle: bool = True, rank: int = 0, world: int = 1):
        self.shards = np.asarray(positions_shards)  # shard of each dataset position
        self.seed, self.shuffle, self.rank, self.world = seed, shuffle, rank, world
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def order(self) -> np.ndarray:
        pos = np.arange(len(self.shards))
        if self.shuffle:
            rng = np.random.default_rng([self.seed, self.epoch])
            groups = [pos[self.shards == s] for s in np.unique(self.shards)]
            pos = np.concatenate([rng.permutation(groups[j]) for j in rng.permutation(len(groups))])
        if self.world > 1:  # equal share per rank (wrapping), contiguous so each rank reads whole shards
            per = -(-len(pos) // self.world)
            pos = np.resize(pos, per * self.world)[self.rank * per:(self.rank + 1) * per]
        return pos

    def __iter__(self):
        return iter(self.order()[self.start:].tolist())

    def __len__(self) -> int:
        return max(0, len(self.order()) - self.start)


def make_loader(ds: SampleDataset, cfg: TrainConfig, shuffle: bool, rank: int = 0, world: int = 1,
                batch_size: int | None = None):
    """A DataLoader over `ds` with the shard-aware sampler; returns (loader, sampler)."""
    from torch.utils.data import DataLoader

    sampler = ShardShuffleSampler(ds.indices // ds.shard_samples, cfg.seed, shuffle, rank, world)
    kw = dict(num_workers=cfg.workers, persistent_workers=False)
    if cfg.workers > 0:
        kw.update(prefetch_factor=cfg.prefetch, multiprocessing_context="spawn")
    loader = DataLoader(ds, batch_size=batch_size or cfg.batch_size, sampler=sampler, drop_last=False,
                        generator=torch.Generator().manual_seed(cfg.seed), **kw)
    return loader, sampler
