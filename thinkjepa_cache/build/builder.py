"""`build`: manifest -> store. Decode ahead in worker processes, batch the frozen models, write behind.

Work is done shard by shard in manifest order: a shard's samples are batched in a fixed way, encoded,
and handed to a writer thread that stores the whole shard and then its `done` markers. A rerun skips
shards whose samples are all committed or recorded as failed (`retry_failed` redoes those), so a killed
build resumes, and because batches never depend on timing, reruns give identical arrays.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..datasets import get_adapter
from ..encoders.qwen import QwenThinker
from ..encoders.resolve import ModelChoice
from ..encoders.vjepa import VJEPAEncoder
from ..formats.lerobot_writer import recorded_env
from ..formats.pipeline import Pipeline
from ..infra.errors import CorruptData, SampleError, UserError
from ..infra.lease import store_lease
from ..tools.inspection import schema_problems
from .decode import PreparedSample, prepare_sample
from ..store import (ArraySpec, Store, StoreDims, StoreHeader, config_difference, delete, encode, exists, fingerprint, location,
                    store_schema, stream_means, tables)


@dataclass
class BuildResult:
    store: str  # the store's location (a path or a URL)
    committed: int  # samples written by this run
    failed: dict[int, str] = field(default_factory=dict)  # every failure recorded in the store
    skipped: int = 0  # samples already committed before this run


def auto_decode_workers(device: torch.device) -> int:
    """Decode processes that do not take cores from the models: on CPU the cores torch's threads leave
    free (none on a 2-core machine, where inline decoding is faster), on a GPU all but one, up to 4."""
    import os

    cores = os.cpu_count() or 1
    spare = cores - 1 if device.type == "cuda" else cores - torch.get_num_threads()
    return max(0, min(4, spare))


def pick_dtype(dtype: str, device: torch.device) -> torch.dtype:
    if dtype == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    if dtype not in ("float32", "bfloat16", "float16"):
        raise UserError(f"--dtype must be auto, float32, bfloat16 or float16, got {dtype!r}")
    return getattr(torch, dtype)


class Models:
    """The two frozen encoders, loaded once per process."""

    def __init__(self, choice: ModelChoice, pipe: Pipeline, device: torch.device, dtype: torch.dtype):
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()  # our own bar reports progress
        self.vjepa = VJEPAEncoder(choice.vjepa, device, dtype)
        self.vlm = QwenThinker(choice.vlm, pipe.vlm, device, dtype)
        self.dtype = dtype
        self.future_block = pipe.vjepa.future_block_frames * pipe.vjepa.repeat_frames  # frames fed per forward; 0 = all

    def identity(self) -> dict:
        return {"vjepa": self.vjepa.identity, "vlm": self.vlm.identity, "compute_dtype": str(self.dtype).split(".")[-1]}


def store_dims(pipe: Pipeline, models: Models) -> StoreDims:
    """The schema's inputs from the pipeline, the loaded models and the dataset adapter."""
    s, v = pipe.sampling, pipe.vlm
    tub, rep = models.vjepa.tubelet, pipe.vjepa.repeat_frames
    return StoreDims(
        past_steps=s.past_frames * rep // tub, future_steps=s.future_frames * rep // tub,
        patches=models.vjepa.patches, dim=models.vjepa.dim, layers=len(v.layers), vlm_dim=models.vlm.dim,
        enc_tokens=v.max_enc_tokens, ar_tokens=v.max_new_tokens - 1,  # the fed-back tokens: all but the last
        past_frames=s.past_frames, future_frames=s.future_frames, vlm_frames=s.vlm_frames,
        logical_dtype=pipe.store.dtype, keep_tokens=pipe.store.keep_tokens, compress_features=pipe.store.compress_features,
        span_means=len(models.vlm.special_ids.get("think", [])) == 2,
        vision=models.vlm.vision_shape(s.vlm_frames) if v.keep_vision else None,
        targets=get_adapter(pipe.dataset.adapter).target_specs(pipe))


def array_specs(pipe: Pipeline, models: Models) -> list[ArraySpec]:
    return store_schema(store_dims(pipe, models))


def build_config(pipe: Pipeline, models: Models, rows: list[dict], collection: dict | None = None) -> dict:
    """What must match for a rerun to resume into an existing store; `collection`: the env collected
    episodes were recorded in (formats.lerobot_writer.recorded_env), where `collect` recorded them."""
    config = {"pipeline": pipe.to_dict(), "models": models.identity(),
              "manifest": fingerprint([[r["sample_id"], r["split"], r["video"], r["label"], r["annotation"]] for r in rows])}
    return config if collection is None else {**config, "collection": collection}


# which pipeline key sets the size of each kind of array (for the memory check's message)
SIZED_BY = {"vjepa/past": "sampling.past_frames", "vjepa/future": "sampling.future_frames",
            "vlm/enc": "vlm.max_enc_tokens", "vlm/ar": "vlm.max_new_tokens", "vlm/vision": "sampling.vlm_frames",
            "vlm/deepstack": "sampling.vlm_frames", "frames/": "sampling.past_frames / future_frames",
            "targets/": "sampling.past_frames / future_frames"}
WORKING_COPIES = 3  # a shard in memory: the padded numpy rows, the models' outputs, their float32 copies for the means


def check_shard_memory(pipe: Pipeline, models: Models, samples: int | None = None) -> None:
    """Refuse, before anything is created, a pipeline whose one shard cannot fit in memory (a typo such
    as a huge token or frame count would otherwise fail in an allocation after the store was made). A
    shard holds at most `samples` (the manifest's rows): a large shard_samples on a small dataset is
    only as big as the dataset."""
    sizes = {sp.name: int(np.prod(sp.shape, dtype=np.int64)) * np.dtype(sp.dtype).itemsize
             for sp in array_specs(pipe, models)}
    per_shard = pipe.store.shard_samples if samples is None else max(1, min(pipe.store.shard_samples, samples))
    need = WORKING_COPIES * sum(sizes.values()) * per_shard
    avail = available_memory()
    if need <= 0.8 * avail:
        return
    name = max(sizes, key=sizes.get)
    key = next((v for k, v in SIZED_BY.items() if name.startswith(k)), "the pipeline")
    section, _, field_name = key.partition(".")
    value = getattr(getattr(pipe, section, None), field_name.split(" ")[0], None) if field_name else None
    raise UserError(f"{pipe.dataset.name}: one shard needs about {need / 1e9:.1f} GB of memory ({per_shard} samples a "
                    f"shard; the largest array, {name}, takes {sizes[name] / 1e6:.0f} MB a sample "
                    f"and is sized by {key}{f' = {value}' if value is not None else ''}), more than the "
                    f"{avail / 1e9:.1f} GB available; lower {key} or store.shard_samples")


def available_memory() -> int:
    """Bytes of memory available to a new allocation (Linux MemAvailable; free pages elsewhere)."""
    import os

    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def open_or_create(loc: str, pipe: Pipeline, models: Models, rows: list[dict], overwrite: bool,
                   collection: dict | None = None) -> Store:
    config = build_config(pipe, models, rows, collection)
    if exists(loc) and not Store.is_ours(loc):  # never delete or write into what a build did not make
        raise UserError(f"{loc} holds files that are not a thinkjepa store; nothing was changed there: choose a new or "
                        "empty --store (--overwrite replaces only a thinkjepa store)")
    if overwrite or Store.is_creating(loc):  # a store half-made by a killed build is ours to recreate
        delete(loc)
    if exists(loc):
        store = Store.open(loc, mode="r+")
        stored = store.attrs.get("build", {})
        if "collection" not in stored:  # made before stores recorded it: resumes as it was made
            config.pop("collection", None)
        diff = config_difference(stored, config)
        if diff:
            raise UserError(f"{loc} was built with a different config ({diff[0]}"
                            f"{f'; and {len(diff) - 1} more' if len(diff) > 1 else ''}); pass --overwrite or use another --store")
        damage = schema_problems(store)  # e.g. an array's zarr.json deleted: its samples are not "already done"
        if damage:
            raise UserError(f"{loc}: {damage[0]}; the store's layout itself is damaged, which a resume cannot repair: "
                            "rebuild it with --overwrite (or restore the file)")
        try:
            store.table(tables.SAMPLES)
        except CorruptData:  # derived from the manifest alone: rewritten, exactly as at creation
            store.put_table(tables.SAMPLES, {"sample": np.arange(len(rows)), **sample_columns(rows)})
        return store
    header = StoreHeader(pipe.dataset.name, pipe.dataset.task, store_dims(pipe, models), len(rows),
                         min(pipe.store.shard_samples, len(rows)), tuple(pipe.vlm.layers), pipe.vlm.prompt,
                         models.identity(), models.vlm.special_ids, config)
    return Store.create(loc, header, pipe.store.clevel, samples=sample_columns(rows))


def sample_columns(rows: list[dict]) -> dict[str, list]:
    """The samples table's columns, from the manifest rows (written at creation, and again by a build
    that finds the table damaged)."""
    return {"sample_id": [r["sample_id"] for r in rows], "split": [r["split"] for r in rows],
            "source": [r["video"] for r in rows], "group": [r.get("group", "") for r in rows],
            "label": [r.get("label", -1) for r in rows]}


class DecodeAhead:
    """Bounded look-ahead over prepare_sample in a process pool (or inline with workers=0), in order."""

    def __init__(self, jobs: list[tuple[int, dict]], root: Path, pipe: Pipeline, workers: int, ahead: int):
        self.jobs, self.root, self.pipe = deque(jobs), str(root), pipe
        self.pool = mp.get_context("spawn").Pool(workers) if workers > 0 else None
        self.ahead = max(1, ahead)
        self.pending: deque = deque()

    def _submit(self):
        while self.jobs and len(self.pending) < self.ahead:
            i, row = self.jobs.popleft()
            args = (i, row, self.root, self.pipe)
            self.pending.append(self.pool.apply_async(prepare_sample, args) if self.pool else args)

    def next(self):
        self._submit()
        item = self.pending.popleft()
        out = item.get() if self.pool else prepare_sample(*item)
        self._submit()
        return out

    def close(self):
        if self.pool:
            self.pool.terminate()
            self.pool.join()


def encode_batch(models: Models, batch: list[PreparedSample], vlm: bool = True) -> list[dict]:
    """Run the frozen models on one batch; past and future windows in separate V-JEPA forwards, and
    with vjepa.future_block_frames each rollout block of the future in its own forward. vlm False: the
    VLM is not run (its result None)."""
    past = models.vjepa.encode(torch.from_numpy(np.stack([s.past for s in batch])))  # [B, Tp/2, P, D]
    fut = torch.from_numpy(np.stack([s.future for s in batch]))  # [B, Tf*rep, H, W, 3] frames as fed
    step = models.future_block or fut.shape[1]
    future = torch.cat([models.vjepa.encode(fut[:, k:k + step]) for k in range(0, fut.shape[1], step)], dim=1)  # [B, Tf/2, P, D]
    if not vlm:
        return [{"past": past[i], "future": future[i], "vlm": None} for i in range(len(batch))]
    states = models.vlm.run(torch.from_numpy(np.stack([s.vlm for s in batch])), [s.clip.vlm for s in batch],
                            [s.fps for s in batch], [s.prompt for s in batch])
    return [{"past": past[i], "future": future[i], "vlm": states[i]} for i in range(len(batch))]


def _batches(items: list, size: int):
    """Batches of up to `size` samples in order; clips of another frame size start a new batch
    (each model call stacks frames of one size; videos of one dataset may differ)."""
    batch: list = []
    for item in items:
        if batch and (len(batch) == size or item.past.shape != batch[0].past.shape or item.vlm.shape != batch[0].vlm.shape):
            yield batch
            batch = []
        batch.append(item)
    if batch:
        yield batch


def shard_arrays(specs: dict[str, ArraySpec], pipe: Pipeline, n: int, results: dict[int, tuple],
                 think: list[int]) -> tuple[dict, list[str]]:
    """(dense numpy rows for one shard, generated texts) from per-sample results: pad values where a
    sample is shorter or failed; the per-layer means from the unrounded states. A sample encoded without
    the VLM (its "vlm" None) keeps the VLM arrays' pad values and lengths 0."""
    out = {name: np.full((n, *sp.shape), sp.pad, dtype=sp.dtype) for name, sp in specs.items()
           if name not in ("done", "failed")}
    text = [""] * n
    logical = pipe.store.dtype
    for k, (prep, enc) in results.items():
        out["vjepa/past"][k] = encode(enc["past"], logical)
        out["vjepa/future"][k] = encode(enc["future"], logical)
        out["frames/past"][k], out["frames/future"][k] = prep.clip.past, prep.clip.future
        out["frames/vlm"][k], out["frames/boundary"][k] = prep.clip.vlm, prep.clip.boundary
        for name, value in prep.targets.items():
            out[f"targets/{name}"][k] = value
        out["meta/num_frames"][k], out["meta/fps"][k] = prep.num_frames, prep.fps
        v = enc["vlm"]
        if v is None:
            out["vlm/enc_len"][k], out["vlm/ar_len"][k] = 0, 0
            continue
        s_len, a_len = v.enc.shape[1], v.ar.shape[1]
        if "vlm/enc" in out:
            out["vlm/enc"][k, :, :s_len] = encode(v.enc, logical)
            out["vlm/ar"][k, :, :a_len] = encode(v.ar, logical)
        out["vlm/enc_len"][k], out["vlm/ar_len"][k] = s_len, a_len
        enc_ids, ar_ids = v.enc_ids.cpu().numpy(), v.ar_ids.cpu().numpy()
        out["vlm/enc_ids"][k, :s_len], out["vlm/ar_ids"][k, :a_len] = enc_ids, ar_ids
        unrounded = [x.detach().float().cpu().numpy()[None] for x in (v.enc, v.ar)]  # [1, L, S, Dc] each
        for name, mean in stream_means(*unrounded, [s_len], [a_len], enc_ids[None], ar_ids[None], think).items():
            out[name][k] = mean[0]  # [L, Dc]
        text[k] = v.text
        if v.vision is not None:
            out["vlm/vision"][k], out["vlm/deepstack"][k] = encode(v.vision, logical), encode(v.deepstack, logical)
    return out, text


class ShardWriter:
    """Writes finished shards in a background thread; errors surface on the next put or on close."""

    def __init__(self, store: Store):
        self.store = store
        self.q: queue.Queue = queue.Queue(maxsize=2)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while (item := self.q.get()) is not None:
            try:
                self.store.write_shard(*item)
            except BaseException as e:  # handed to the main thread
                self.error = e
                return

    def put(self, *item):
        if self.error:
            raise self.error
        self.q.put(item)

    def close(self):
        self.q.put(None)
        self.thread.join()
        if self.error:
            raise self.error


def pending_shards(store: Store, rows: list[dict], limit: int | None, retry_failed: bool,
                   shards: list[int] | None = None) -> tuple[list[int], int]:
    """(shards still to build, samples already committed in the others); `limit` keeps the shards
    holding the first `limit` samples (whole shards, so batches and arrays match a full build)."""
    shards = list(shards if shards is not None else range(store.num_shards))
    if limit is not None:
        last = -(-min(limit, len(rows)) // store.shard_samples)
        shards = [sh for sh in shards if sh < last]
    done = store.done_mask()
    failed_before = np.zeros_like(done)
    failed_before[list(store.failures())] = True
    resolved = done | (failed_before & ~retry_failed)
    todo = [sh for sh in shards if not resolved[slice(*store.shard_range(sh))].all()]
    skipped = int(sum(done[slice(*store.shard_range(sh))].sum() for sh in shards if sh not in todo))
    return todo, skipped


def run_build(pipe: Pipeline, rows: list[dict], root: Path, store_path, models: Models, *, overwrite: bool = False,
              retry_failed: bool = False, limit: int | None = None, decode_workers: int = 1,
              progress=lambda n=1: None, shards: list[int] | None = None, fence=None) -> BuildResult:
    """Build (or resume) the store for `rows`; returns counts and the failures of this run.

    The store always holds the whole manifest; `limit` builds only the shards holding the first
    `limit` samples. `shards` restricts the work to those shards (a distributed task's share). The build
    holds the store's lease (docs/store.md, single writer); a dask shard task works under its client's
    lease instead and passes `fence`, called before each shard's commit.
    """
    if fence is None:
        check_shard_memory(pipe, models, len(rows))  # before anything is made, the lease included
        with store_lease(location(store_path)) as lease:
            return run_build(pipe, rows, root, store_path, models, overwrite=overwrite, retry_failed=retry_failed,
                             limit=limit, decode_workers=decode_workers, progress=progress, shards=shards,
                             fence=lease.check)
    store = open_or_create(location(store_path), pipe, models, rows, overwrite, collected(root))
    todo, skipped = pending_shards(store, rows, limit, retry_failed, shards)
    progress(skipped)
    result = BuildResult(location(store_path), 0, skipped=skipped)
    result.committed = build_shards(store, pipe, rows, root, models, todo, decode_workers, progress, fence)
    result.failed = store.failures()  # this run's and earlier ones: the exit code reports them all
    return result


def collected(root) -> dict | None:
    """The env the dataset at `root` was recorded in by `collect`, or None (another dataset, or no root)."""
    return None if root is None else recorded_env(root)


def build_shards(store: Store, pipe: Pipeline, rows, root: Path | None, models: Models, todo: list[int], decode_workers: int,
                 progress, fence, feeder=None, vlm: bool = True) -> int:
    """Decode, encode and write the shards `todo` of a store already checked against this build; `rows`
    maps each sample index of those shards to its manifest row (a list, or a dict of one shard's rows).
    `fence` is called before each shard's commit. `feeder` gives the samples already prepared, in order
    (in_memory.py: frames that are not in a dataset); by default they are decoded from `root`. vlm False
    (in_memory.py only): the VLM is not run and its arrays keep their pad values. Returns the samples
    committed."""
    specs = store.schema()
    think = models.vlm.special_ids.get("think", [])
    jobs = [(i, rows[i]) for sh in todo for i in range(*store.shard_range(sh))]
    bs = max(1, min(pipe.vjepa.batch_size, pipe.vlm.batch_size))
    if feeder is None:
        feeder = DecodeAhead(jobs, root, pipe, decode_workers, ahead=2 * bs + decode_workers)
    writer = ShardWriter(store)
    committed = 0
    try:
        for sh in todo:
            lo, hi = store.shard_range(sh)
            prepared, reasons = [], [""] * (hi - lo)
            for _ in range(lo, hi):
                item = feeder.next()
                if isinstance(item, tuple):
                    reasons[item[0] - lo] = item[1]
                    continue
                try:
                    models.vlm.check_prompt(item.clip.vlm, item.fps, item.prompt)
                    prepared.append(item)
                except SampleError as e:
                    reasons[item.index - lo] = f"{rows[item.index]['sample_id']}: {e}"
            results: dict[int, tuple] = {}
            for batch in _batches(prepared, bs):
                for prep, enc in zip(batch, encode_batch(models, batch, vlm)):
                    results[prep.index - lo] = (prep, enc)
            done_rows = np.array([k in results for k in range(hi - lo)])
            failed_rows = np.array([bool(r) for r in reasons])
            arrays, texts = shard_arrays(specs, pipe, hi - lo, results, think)
            fence()  # still the store's one writer
            writer.put(sh, arrays, done_rows, failed_rows, reasons, texts)
            committed += int(done_rows.sum())
            progress(hi - lo)
    finally:
        feeder.close()
        writer.close()
    return committed
