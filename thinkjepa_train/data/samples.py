"""Stage-one store -> training batches: lazy whole-shard reads, split selection, shard-aware shuffling.

Only the per-sample latents and VLM features are read lazily, a shard at a time; the small per-sample
arrays (lengths, token ids, targets, splits) are loaded once. FiLM, adaLN and the VLM-only head need
only the masked token mean of each VLM layer (a bias-free linear map of a mean is the mean of the
mapped tokens): a v2 store caches those means, so they read [L, Dc] per sample and never the tokens;
cross-attention, and token filters no cached mean serves, read the tokens. `guidance_plan` decides.
bf16 latents stay bf16 tensors until they reach the device.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from thinkjepa_cache.datasets import get_adapter
from thinkjepa_cache.infra.errors import RuntimeFailure, UserError
from thinkjepa_cache.store import Store, fingerprint, location, thinking_span

from ..config.layout import Layout
from ..config.settings import TrainConfig
from ..models.guidance import reads_tokens
from ..models.kinds import model_kind, uses_vlm
from ..tasks import Task, Window, get_task, task_names


def resolve_task(cfg: TrainConfig, store: Store) -> Task:
    """--task, else the task the store records (every store records its pipeline's task)."""
    if cfg.task:
        return get_task(cfg.task)
    stored = store.header.task
    if stored not in task_names():
        raise UserError(f"{store.location}: cannot tell the task from the store (dataset {store.header.dataset!r}, "
                        f"task {stored!r}); pass --task, or register that task (docs/tasks.md)")
    return get_task(stored)


def guided_by_tokens(cfg: TrainConfig) -> bool:
    """Whether a predictor's guidance reads the VLM's tokens (xattn) rather than their per-layer means."""
    return reads_tokens(cfg) and model_kind(cfg).has_predictor


def guidance_plan(cfg: TrainConfig, store: Store) -> dict[str, str]:
    """Per VLM stream the cheapest array that serves the options: the cached mean (all valid tokens, or
    with the thinking span left out) for FiLM/adaLN/vlm-mlp, the tokens for cross-attention and for
    filters no cached mean serves (--enc-tokens, --drop-tokens think or ids), and v1 stores."""
    if not uses_vlm(cfg):
        return {}
    plan = {}
    tokens = guided_by_tokens(cfg)
    cached = store.version >= 2  # a v1 store mid-upgrade has means for some shards only
    for s in cfg.sources:
        if s == "vision":
            plan[s] = "vlm/vision"
            continue
        suffix = {"": "_mean", "think-span": "_mean_nospan"}.get(cfg.drop_tokens)
        mean = f"vlm/{s}{suffix}" if suffix else None
        cut = s == "enc" and cfg.enc_tokens > 0
        counted = cfg.guidance_batch_mean  # the v1 batch mean weighs each sample by its token count
        plan[s] = mean if mean and cached and not tokens and not cut and not counted and store.has(mean) else f"vlm/{s}"
    return plan


def required_arrays(cfg: TrainConfig, task: Task, plan: dict[str, str]) -> list[str]:
    """The store arrays this task, model and conditioning read; checked before training starts."""
    need = ["vjepa/past", "vjepa/future", "done", "frames/past"]
    for s, name in plan.items():
        need += [name] if s == "vision" or name.endswith(("_mean", "_nospan")) else [name, f"vlm/{s}_len", f"vlm/{s}_ids"]
    return need + task.arrays(cfg) + task.small_arrays(cfg)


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
    ids = store.header.special_ids.get("think")
    if not ids or (pair and len(ids) != 2):
        raise UserError(f"{store.location}: the store does not record the <think> and </think> token ids; "
                        "pass --drop-tokens as ids")
    return [int(i) for i in ids]


def drop_ids(spec: str, store: Store) -> list[int]:
    if spec in ("", "think-span"):
        return []
    if spec == "think":
        return think_ids(store)
    return [int(x) for x in spec.split(",")]


class StoreData:
    """One store opened for training: its header, the checks, the layout, split indices and the small
    arrays in memory. Shapes come from the header, never from the arrays."""

    def __init__(self, cfg: TrainConfig):
        self.path = location(cfg.store)
        store = Store.open(self.path)
        self.header = store.header
        self.cfg, self.task = cfg, resolve_task(cfg, store)
        self.plan = guidance_plan(cfg, store)
        self.reads = required_arrays(cfg, self.task, self.plan)
        self._check_arrays(store)
        self.fingerprint = {"path": str(self.path), "created": self.header.created, "build": fingerprint(self.header.build)}
        self.done = store.done_mask()
        self.split = store.strings("split")
        self.sample_id = store.strings("sample_id")
        self.sample_columns = store.sample_columns()
        self._guidance_inputs(store)
        self.task_data = self.task.load(store, cfg)  # the task's small arrays and flags
        self.layout = self._layout()

    @property
    def shard_samples(self) -> int:
        return self.header.shard_samples

    @property
    def tp_all(self) -> int:
        """Latent steps of the stored past window (a run may use fewer: --past-steps)."""
        return self.header.dims.past_steps

    def _check_arrays(self, store: Store) -> None:
        """Every array this run reads is in the store, and its committed shards exist; each gap is a
        UserError that says how to get what is missing."""
        cfg, missing = self.cfg, [a for a in self.reads if not store.has(a)]
        if any(a in ("vlm/enc", "vlm/ar") for a in missing) and store.has("vlm/enc_mean"):
            why = f"--conditioning {cfg.conditioning}" if reads_tokens(cfg) else f"--drop-tokens {cfg.drop_tokens!r} / --enc-tokens"
            raise UserError(f"{self.path}: the store was built without VLM tokens (means only), which {why} needs; "
                            "use --conditioning film or adaln, or rebuild with --tokens")
        if "vlm/vision" in missing:
            raise UserError(f"{self.path}: --sources vision needs vlm/vision, which this store lacks; "
                            "rebuild it with vlm.keep_vision = true in the pipeline")
        why = self.task.explain_missing(store, cfg, missing) if missing else None
        if why:
            raise UserError(why)
        if missing:
            raise UserError(f"{self.path}: task {self.task.name!r} with model {cfg.model!r} needs arrays {missing}, "
                            f"which this store lacks; rebuild it with a pipeline for this task")
        bad = store.integrity_problems([a for a in self.reads if a.startswith(("vjepa/", "vlm/"))
                                        and not a.endswith(("_len", "_ids"))])
        if bad:
            raise UserError(f"{self.path}: {bad[0]}{f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''}; "
                            "run `thinkjepa-cache verify` and rebuild the store")

    def _guidance_inputs(self, store: Store) -> None:
        """The VLM layers, dropped token ids, thinking-span markers and (for streams read as tokens) the
        token ids and lengths, loaded once."""
        cfg = self.cfg
        self.layer_index: list[int] = []
        self.drop: list[int] = []
        self.span: list[int] = []  # [<think>, </think>] ids with --drop-tokens think-span
        self.small: dict[str, np.ndarray] = {}
        if not uses_vlm(cfg) or cfg.sources == ["vision"]:  # the vision stream is one level of tokens
            return
        token_streams = [s for s, name in self.plan.items() if name == f"vlm/{s}"]  # read as tokens
        self.layer_index = select_layers(cfg.layers, list(self.header.layers))
        self.drop = drop_ids(cfg.drop_tokens, store)
        if cfg.drop_tokens == "think-span" and token_streams:  # the cached _nospan means need no span here
            self.span = think_ids(store, pair=True)
        # token ids of the streams guidance reads; both streams with think-span, which is found across them
        for s in ["enc", "ar"] if self.span else token_streams:
            self.small[f"{s}_len"] = store.read(f"vlm/{s}_len", slice(None))
            self.small[f"{s}_ids"] = store.read(f"vlm/{s}_ids", slice(None))

    def _layout(self) -> Layout:
        """The shapes the model is built for: the header's dims cut to the run's window and streams."""
        cfg, h, d = self.cfg, self.header, self.header.dims
        tp_all, tf_all, fps = d.past_steps, d.future_steps, h.frames_per_step
        tp = cfg.past_steps or tp_all
        tf = cfg.future_steps or self.task.future_steps(cfg, tp, tf_all)
        if tp > tp_all or tf > tf_all:
            raise UserError(f"--past-steps {tp} / --future-steps {tf}: the store holds {tp_all} past and {tf_all} future steps")
        self.task.check_future_steps(tf, tf_all)
        g = int(round(d.patches ** 0.5))
        if g * g != d.patches:
            raise UserError(f"{self.path}: {d.patches} patches per step is not a square grid")
        dc = s_enc = s_ar = 0
        if uses_vlm(cfg) and cfg.sources == ["vision"]:  # [S_vis, Dc] vision-tower tokens
            s_enc, dc = d.vision[0], d.vlm_dim
        elif uses_vlm(cfg):
            dc = d.vlm_dim
            s_enc = d.enc_tokens if "enc" in cfg.sources else 0
            s_ar = d.ar_tokens if "ar" in cfg.sources else 0
        joints = 0
        traj = d.targets.get("trajectory")
        if traj is not None:  # [frames, J, 3]
            if traj.shape[0] != (tp_all + tf_all) * fps:
                raise UserError(f"{self.path}: targets/trajectory has {traj.shape[0]} frames, expected past + future "
                                f"= {(tp_all + tf_all) * fps}")
            joints = traj.shape[1]
        return Layout(tp, tf, tf_all, d.patches, (g, g), d.dim, fps, tuple(h.layers[i] for i in self.layer_index), dc,
                      s_enc, s_ar, joints, **self.task.layout_fields(h))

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

    def column(self, name: str) -> np.ndarray:
        """A per-sample column of the store's samples table (e.g. `eval --by`), by its name or by what the
        dataset calls its group (Physion's scenario, EgoDex's task)."""
        alias = None
        pipe = self.header.pipeline
        if pipe is not None and name not in self.sample_columns:
            alias = get_adapter(pipe.dataset.adapter).group_name
        if name in self.sample_columns:
            key = name
        elif name == alias and "group" in self.sample_columns:
            key = "group"
        else:
            known = [c for c in self.sample_columns if c not in ("sample_id", "source")] + ([alias] if alias else [])
            raise UserError(f"{self.path}: no per-sample column {name!r} (it has {', '.join(known)}); stores built "
                            "before group and label were recorded have split only: rebuild to group by them")
        return Store.open(self.path).strings(key)

    def chosen(self, indices) -> np.ndarray:
        """Store indices chosen by a caller, checked: in range and committed."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        bad = idx[(idx < 0) | (idx >= len(self.done))]
        if len(bad):
            raise UserError(f"{self.path}: sample index {int(bad[0])} is outside the store (0..{len(self.done) - 1})")
        pending = idx[~self.done[idx]]
        if len(pending):
            raise UserError(f"{self.path}: sample {int(pending[0])} ({self.sample_id[pending[0]]}) is not committed "
                            "(failed or not built yet)")
        return idx

    def dataset(self, split: str, full_future: bool = False, permute_vlm: int | None = None,
                start: str = "boundary", indices: np.ndarray | None = None,
                permute_actions: int | None = None) -> "SampleDataset":
        """The split as a Dataset; `permute_vlm` (a seed) gives every sample the VLM features of another
        sample of the split (a random cyclic derangement), the control for the guidance gain, and
        `permute_actions` its actions (the control for what the actions are worth). start
        "clip" (with full_future): the context is the clip's first past steps and every later step is
        future (release v1's rollout); "boundary": the last past steps, the stored future after them.
        `indices`: these committed store indices instead of the split's."""
        idx = self.indices(split) if indices is None else self.chosen(indices)
        vlm_from = None if permute_vlm is None else derangement(idx, permute_vlm, split, "VLM features")
        actions_from = None if permute_actions is None else derangement(idx, permute_actions, split, "actions")
        return SampleDataset(self, idx, full_future, vlm_from, from_clip_start=full_future and start == "clip",
                             actions_from=actions_from)


def derangement(idx: np.ndarray, seed: int, split: str, what: str) -> np.ndarray:
    """Per position, another sample of `idx` (a random cyclic derangement: no sample keeps its own)."""
    if len(idx) < 2:
        raise UserError(f"split {split!r} has {len(idx)} sample: permuting {what} needs at least 2")
    cycle = np.random.default_rng([seed, len(idx)]).permutation(len(idx))
    out = np.empty_like(idx)
    out[cycle] = idx[np.roll(cycle, -1)]  # position cycle[k] reads sample cycle[k+1]: no fixed point
    return out


class SampleDataset(Dataset):
    """One sample per item as tensors (latents in the store's dtype, bf16 stays bf16; the rest float32);
    the store is opened lazily in each worker process."""

    def __init__(self, data: StoreData, indices: np.ndarray, full_future: bool = False,
                 vlm_from: np.ndarray | None = None, from_clip_start: bool = False, actions_from: np.ndarray | None = None):
        self.data = data  # the opened store: header, config, task, layout, small arrays (no open handles)
        self.indices = indices
        self.vlm_from = vlm_from  # per position: the sample whose VLM features it reads (None = its own)
        self.actions_from = actions_from  # per position: the sample whose actions it reads (None = its own)
        self.full_future = full_future  # rollout evaluation reads every stored future step
        self.from_clip_start = from_clip_start  # the window starts at the clip's first step
        self._store: Store | None = None
        self._shard: dict[str, tuple[int, torch.Tensor]] = {}  # per array: (shard, its rows)
        self.memory: dict[str, dict[int, torch.Tensor]] | None = None  # hold_in_memory: every shard, per array

    @property
    def layout(self) -> Layout:
        return self.data.layout

    @property
    def shard_samples(self) -> int:
        return self.data.shard_samples

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def future_steps(self) -> int:
        """Latent steps after the context in each item."""
        lay = self.layout
        if self.from_clip_start:
            return self.data.tp_all - lay.past_steps + lay.stored_future_steps
        return lay.stored_future_steps if self.full_future else lay.future_steps

    @property
    def store(self) -> Store:
        if self._store is None:
            self._store = Store.open(self.data.path)
        return self._store

    def _read_shard(self, name: str, sh: int) -> torch.Tensor:
        lo = sh * self.shard_samples
        rows = self.store.read_tensor(name, lo, lo + self.shard_samples)
        if rows.is_floating_point() and (name.startswith(("vjepa/", "vlm/")) or name in self.data.task.finite_arrays):
            self._check_finite(name, lo, rows)
        return rows

    def _check_finite(self, name: str, lo: int, rows: torch.Tensor) -> None:
        """Model inputs must be finite: a NaN would train every weight to NaN. Checked once per shard read,
        on the committed rows (a failed sample's rows hold pad values and are never read)."""
        bad = ~torch.isfinite(rows).flatten(1).all(1) & torch.from_numpy(self.data.done[lo:lo + len(rows)])
        if bad.any():
            idx = (torch.nonzero(bad).flatten() + lo).tolist()
            ids = ", ".join(f"{i} ({self.data.sample_id[i]})" for i in idx[:5])
            raise RuntimeFailure(f"{self.data.path}: {name} holds non-finite values in {len(idx)} committed sample(s): {ids}"
                                 f"{' ...' if len(idx) > 5 else ''}; run `thinkjepa-cache verify {self.data.path}` and "
                                 "rebuild those samples (nothing was trained on them)")

    def row(self, name: str, i: int) -> torch.Tensor:
        """Sample i of one array. The shard holding it is read whole and kept until the next shard is
        asked for: the shard-aware sampler visits a shard's samples together, so each shard is read once
        per epoch in one call instead of one call per sample (with hold_in_memory: read once, kept)."""
        sh = i // self.shard_samples
        if self.memory is not None:
            per = self.memory.setdefault(name, {})
            if sh not in per:
                per[sh] = self._read_shard(name, sh)
            return per[sh][i - sh * self.shard_samples]
        cached = self._shard.get(name)
        if cached is None or cached[0] != sh:
            cached = (sh, self._read_shard(name, sh))
            self._shard[name] = cached
        return cached[1][i - sh * self.shard_samples]

    def lazy_arrays(self) -> list[str]:
        """The arrays read per sample through `row` (the small ones are loaded once by StoreData)."""
        per_sample = self.data.task.arrays(self.data.cfg)
        return [n for n in self.data.reads if n in per_sample or n.startswith(("vjepa/", "vlm/")) and not n.endswith(("_len", "_ids"))]

    def memory_bytes(self) -> int:
        """Bytes the split's lazily read arrays take when held whole (for --in-memory)."""
        st, shards = self.store, np.unique(self.indices // self.shard_samples)
        total = 0
        for name in self.lazy_arrays():
            shape = st.shape(name)
            rows = sum(min(self.shard_samples, shape[0] - int(sh) * self.shard_samples) for sh in shards)
            total += rows * int(np.prod(shape[1:])) * np.dtype(st.on_disk(name)[0]).itemsize
        return total

    def hold_in_memory(self) -> None:
        """Read every shard of the split once and keep it (host memory; pinned by the loader on CUDA)."""
        self.memory = {}
        for k in range(len(self)):
            self[k]

    def spans(self, i: int) -> dict[str, np.ndarray]:
        """Per stream, the tokens of sample i inside a thinking span (--drop-tokens think-span)."""
        sm = self.data.small
        enc, ar = thinking_span(sm["enc_ids"][i], int(sm["enc_len"][i]), sm["ar_ids"][i], int(sm["ar_len"][i]), *self.data.span)
        return {"enc": enc, "ar": ar}

    def vlm(self, i: int, stream: str, spans: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """Per-layer means [L, Dc] (cached in the store, or reduced here from the tokens), or tokens
        [L, S, Dc] and mask [S] for xattn; the vision stream is one level of every vision-tower token."""
        name = self.data.plan[stream]
        if stream == "vision":
            states = self.row(name, i).float()[None]  # [1, S_vis, Dc]
            return self._reduce(stream, states, torch.ones(states.shape[1], dtype=torch.bool))
        if name != f"vlm/{stream}":  # a cached mean
            return {f"{stream}_mean": self.row(name, i)[self.data.layer_index].float()}  # [L, Dc]
        n = int(self.data.small[f"{stream}_len"][i])
        ids = self.data.small[f"{stream}_ids"][i]
        keep = np.arange(len(ids)) < n
        if stream == "enc" and self.data.cfg.enc_tokens:
            keep &= np.arange(len(ids)) < self.data.cfg.enc_tokens  # --enc-tokens N: the first N prefill tokens
        if self.data.drop:
            keep &= ~np.isin(ids, self.data.drop)
        if stream in spans:
            keep &= ~spans[stream]
        states = self.row(name, i)[self.data.layer_index].float()  # [L, S, Dc]
        return self._reduce(stream, states, torch.from_numpy(keep))

    def _reduce(self, stream: str, states: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """Tokens and mask for xattn (tokens left out are hard-zeroed, not only masked), else the masked
        mean per level [L, Dc]."""
        w = mask.to(states.dtype)
        if guided_by_tokens(self.data.cfg):
            return {f"{stream}_tok": states * w[None, :, None], f"{stream}_mask": mask}
        mean = (states * w[None, :, None]).sum(1) / w.sum().clamp(min=1.0)  # [L, Dc]
        if self.data.cfg.guidance_batch_mean:
            return {f"{stream}_mean": mean, f"{stream}_count": w.sum()}
        return {f"{stream}_mean": mean}

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        i = int(self.indices[k])
        lay = self.layout
        tp, tf, lo = lay.past_steps, self.future_steps, self.data.tp_all - lay.past_steps
        item: dict[str, torch.Tensor] = {"index": torch.tensor(i)}
        if self.from_clip_start:  # context: the clip's first tp steps; future: every step after them
            lo = 0
            seq = torch.cat([self.row("vjepa/past", i), self.row("vjepa/future", i)[:lay.stored_future_steps]])
            item["past"], item["future"] = seq[:tp].clone(), seq[tp:].clone()  # [tp, P, D], [tf, P, D]
        else:
            item["past"] = self.row("vjepa/past", i)[lo:].clone()  # [tp, P, D], a copy: not a view of the shard
            item["future"] = self.row("vjepa/future", i)[:tf].clone()  # [tf, P, D]
        if uses_vlm(self.data.cfg):
            j = i if self.vlm_from is None else int(self.vlm_from[k])
            spans = self.spans(j) if self.data.span else {}
            for s in self.data.cfg.sources:
                item.update(self.vlm(j, s, spans))
        f = lay.frames_per_step
        window = Window(lo * f, (lo + tp) * f, (lo + tp + tf) * f, tp, tf)  # dense frames
        item.update(self.data.task.item(self, i, window))
        if self.actions_from is not None and "actions" in item:  # the same latents, another sample's actions
            item["actions"] = self.data.task.item(self, int(self.actions_from[k]), window)["actions"]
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
                batch_size: int | None = None, device: torch.device | None = None):
    """A DataLoader over `ds` with the shard-aware sampler; returns (loader, sampler). Batches are pinned
    for non-blocking copies to a CUDA device; a split held in memory is served from this process."""
    from torch.utils.data import DataLoader

    sampler = ShardShuffleSampler(ds.indices // ds.shard_samples, cfg.seed, shuffle, rank, world)
    workers = 0 if ds.memory is not None else cfg.workers
    kw = dict(num_workers=workers, persistent_workers=False, pin_memory=device is not None and device.type == "cuda")
    if workers > 0:
        kw.update(prefetch_factor=cfg.prefetch, multiprocessing_context="spawn")
    loader = DataLoader(ds, batch_size=batch_size or cfg.batch_size, sampler=sampler, drop_last=False,
                        generator=torch.Generator().manual_seed(cfg.seed), **kw)
    return loader, sampler
