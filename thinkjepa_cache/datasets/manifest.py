"""Split manifests: one row per sample, stored as Parquet (or CSV / JSONL), validated before any work.

Schema (docs/manifests.md): sample_id (unique str), split (train|val|test), video (path relative to
the dataset root), and optional group (str: scenario or task, used for stratified or grouped splits),
label (int, -1 when unknown), annotation (path relative to root, or ""), extra (JSON object as str).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.json as pajson
import pyarrow.parquet as pq

from ..infra.errors import UserError
from ..infra.paths import resolve_within

SPLITS = ("train", "val", "test")
REQUIRED = ("sample_id", "split", "video")
OPTIONAL = {"group": "", "label": -1, "annotation": "", "extra": "{}"}
SCHEMA = pa.schema([
    ("sample_id", pa.string()), ("split", pa.string()), ("video", pa.string()),
    ("group", pa.string()), ("label", pa.int64()), ("annotation", pa.string()), ("extra", pa.string()),
])


def read_table(path: Path) -> pa.Table:
    """Read a manifest file by its extension (.parquet, .csv, .jsonl)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: manifest not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            return pq.read_table(path)
        if suffix == ".csv":
            return pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(
                column_types={"sample_id": pa.string(), "split": pa.string(), "video": pa.string(),
                              "group": pa.string(), "annotation": pa.string(), "extra": pa.string()},
                strings_can_be_null=False))
        if suffix in (".jsonl", ".json"):
            return pajson.read_json(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise UserError(f"{path}: cannot read manifest ({e})") from None
    raise UserError(f"{path}: unknown manifest format '{suffix}' (use .parquet, .csv or .jsonl)")


def validate_rows(rows: list[dict], source: str, root: Path | None, extra_roots: tuple[Path, ...] = ()) -> list[dict]:
    """Check required columns, unique ids, known splits, and that every path names a file inside the
    dataset root (or one of `extra_roots`: `build --extra-root`); fill optional columns."""
    inside = [p.resolve() for p in ([root] if root is not None else []) + list(extra_roots)]
    if not rows:
        raise UserError(f"{source}: manifest has no rows")
    missing = [c for c in REQUIRED if c not in rows[0]]
    if missing:
        raise UserError(f"{source}: missing required column(s) {', '.join(missing)} (required: {', '.join(REQUIRED)})")
    seen: dict[str, int] = {}
    out = []
    for i, r in enumerate(rows):
        where = f"{source}: row {i}"
        for c in REQUIRED:
            if not isinstance(r.get(c), str) or not r[c]:
                raise UserError(f"{where}: column '{c}' must be a non-empty string, got {r.get(c)!r}")
        sid = r["sample_id"]
        if sid in seen:
            raise UserError(f"{where}: duplicate sample_id '{sid}' (first at row {seen[sid]})")
        seen[sid] = i
        if r["split"] not in SPLITS:
            raise UserError(f"{where} ({sid}): unknown split '{r['split']}' (known: {', '.join(SPLITS)})")
        row = {k: r.get(k) if r.get(k) is not None else v for k, v in OPTIONAL.items()}
        row.update({c: r[c] for c in REQUIRED})
        try:
            label = row["label"]
            if isinstance(label, bool) or not float(label).is_integer():  # 0.9 is not class 0; inf, nan neither
                raise ValueError(f"label {label!r} is not a whole number")
            row["label"] = int(label)
            json.loads(row["extra"])
        except (TypeError, ValueError, OverflowError) as e:
            raise UserError(f"{where} ({sid}): bad label or extra ({e})") from None
        if root is not None:
            for c in ("video", "annotation"):
                if not row[c]:
                    continue
                path, allowed = resolve_within(row[c], root, inside)
                if not allowed:
                    raise UserError(f"{where} ({sid}): {c} path '{row[c]}' resolves to {path}, outside the dataset root "
                                    f"{root}; fix the manifest, or allow that folder with --extra-root")
                if not path.is_file():
                    what = "is a folder, not a file" if path.is_dir() else "does not exist"
                    raise UserError(f"{where} ({sid}): {c} file '{row[c]}' {what} under {root}")
        out.append(row)
    return out


def read_manifest(path: Path, root: Path | None, extra_roots: tuple[Path, ...] = ()) -> list[dict]:
    """Read and validate a manifest; `root` is where its relative paths live (None skips file checks)."""
    return validate_rows(read_table(path).to_pylist(), str(path), root, extra_roots)


def write_manifest(rows: list[dict], path: Path) -> None:
    """Write rows (validated, without file checks) atomically, by the file's extension."""
    path = Path(path)
    rows = validate_rows(rows, str(path), None)
    table = pa.Table.from_pylist(rows, schema=SCHEMA)
    tmp = path.with_name(path.name + ".part")
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        pq.write_table(table, tmp)
    elif suffix == ".csv":
        pacsv.write_csv(table, tmp)
    elif suffix in (".jsonl", ".json"):
        tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))
    else:
        raise UserError(f"{path}: unknown manifest format '{suffix}' (use .parquet, .csv or .jsonl)")
    os.replace(tmp, path)


def release_split(rows: list[dict], method: str, train: float, seed: int, subset: int = 0) -> list[dict]:
    """The public release's EgoDex splits (train and test only; REFERENCE 4b).

    release-v1, per sample: the sorted video paths shuffled with random.Random(seed), the first
    max(1, min(int(N train), N - 1)) to train, the rest to test. release-v2, by task group: the sorted
    groups shuffled with random.Random(seed); `subset` samples (0: all) dealt round-robin over them, each
    group's in path order; the groups shuffled again with a fresh random.Random(seed); train is the
    prefix of that order whose sample count is nearest train x subset (ties: the shorter prefix), the
    other groups test; samples not dealt are left out of the manifest."""
    import random

    out = sorted((dict(r) for r in rows), key=lambda r: r["video"])
    if method == "release-v1":
        random.Random(seed).shuffle(out)
        cut = max(1, min(int(len(out) * train), len(out) - 1)) if len(out) > 1 else len(out)
        for i, r in enumerate(out):
            r["split"] = "train" if i < cut else "test"
        return out
    groups = sorted({r["group"] for r in out})
    random.Random(seed).shuffle(groups)
    members = {g: [r for r in out if r["group"] == g] for g in groups}
    want = min(subset or len(out), len(out))
    dealt: list[dict] = []
    while len(dealt) < want:
        for g in groups:
            if members[g] and len(dealt) < want:
                dealt.append(members[g].pop(0))
    order = list(groups)
    random.Random(seed).shuffle(order)
    counts = [sum(r["group"] == g for r in dealt) for g in order]
    cum = np.cumsum(counts)
    k = 1 + int(np.argmin(np.abs(cum[:-1] - train * want))) if len(order) > 1 else 1
    train_groups = set(order[:k])
    for r in dealt:
        r["split"] = "train" if r["group"] in train_groups else "test"
    return dealt


def assign_splits(rows: list[dict], ratios: dict[str, float], seed: int, by: str = "stratify") -> list[dict]:
    """Deterministic seeded splits.

    by="stratify": rows are shuffled within each (group, label) stratum, interleaved so that each
    stratum is spread evenly along one order, and each row goes to the split most behind its share
    overall, within its label and within its stratum: totals and every label and stratum come close to
    the ratios, even when strata are tiny. by="group": whole groups go to one split (EgoDex: by task).
    by="preset": rows the walker marked split "test" keep it (BAIR's test folder); the rest are
    stratified into train and val. by="table": rows the walker gave a split keep it (a labels table's),
    the rest are stratified.
    """
    if by == "preset-or-stratify":  # Physion: v1.5's test split kept where the walker marked one
        by = "preset" if any(r.get("split") == "test" for r in rows) else "stratify"
    if by == "table":  # a labels table's split where a row has one; the ratios for the rest
        rest = [r for r in rows if r.get("split") not in SPLITS]
        dealt = iter(assign_splits(rest, ratios, seed) if rest else [])
        return [dict(r) if r.get("split") in SPLITS else next(dealt) for r in rows]
    if by == "preset":  # the dataset fixes its test set (BAIR's test/ folder); train/val split the rest
        rest = [r for r in rows if r.get("split") != "test"]
        tv = {"train": ratios["train"], "val": ratios["val"], "test": 0.0}
        total = tv["train"] + tv["val"]
        dealt = iter(assign_splits(rest, {k: v / total for k, v in tv.items()}, seed) if rest and total else [])
        return [dict(r) if r.get("split") == "test" else next(dealt) for r in rows]
    rng = np.random.default_rng(seed)
    names = [s for s in SPLITS if ratios[s] > 0]
    weights = np.array([ratios[s] for s in names], dtype=float)
    counts: dict = {}  # per key ("all", a label, a stratum): rows seen and rows taken per split

    def pick(keys: tuple) -> str:
        """The split most behind its share, summed over the keys' counts; then count the row."""
        score = np.zeros(len(names))
        for key in keys:
            seen, taken = counts.setdefault(key, [0, np.zeros(len(names))])
            score += weights * (seen + 1) - taken
        j = int(np.argmax(score))
        for key in keys:
            counts[key][0] += 1
            counts[key][1][j] += 1
        return names[j]

    out = [dict(r) for r in rows]
    if by == "group":
        groups = sorted({r["group"] for r in out})
        split_of = {groups[j]: pick(("all",)) for j in rng.permutation(len(groups))}
        for r in out:
            r["split"] = split_of[r["group"]]
        return out
    strata: dict[tuple, list[int]] = {}
    for i in sorted(range(len(out)), key=lambda i: out[i]["sample_id"]):
        strata.setdefault((out[i]["group"], out[i]["label"]), []).append(i)
    spread = []  # each stratum's rows spread evenly along the dealing order, so each gets its share
    for s, key in enumerate(sorted(strata)):
        idx = strata[key]
        spread += [((r + 0.5) / len(idx), s, idx[j]) for r, j in enumerate(rng.permutation(len(idx)))]
    for i in (i for _, _, i in sorted(spread)):
        out[i]["split"] = pick(("all", ("label", out[i]["label"]), (out[i]["group"], out[i]["label"])))
    return out


def load_rows(pipe, root: Path | None, manifest: Path | None, simulate_ok: bool = True,
              extra_roots: tuple[Path, ...] = ()):
    """The dataset root and validated manifest rows for a build or a baseline: the given manifest, else
    <root>/manifest.parquet, else a walk of the root with the pipeline's splits; makes physion-sim's
    data on first use."""
    from . import get_adapter  # lazy: brings av, zarr

    root = Path(root) if root else pipe.default_root()
    if not root.is_dir():
        if pipe.dataset.simulate_if_missing and simulate_ok and manifest is None:
            from ..simulate.dataset import simulate_dataset  # lazy: brings av, pybullet

            print(f"no data at {root}: simulating the default {pipe.dataset.name} dataset there", file=sys.stderr)
            simulate_dataset(root, pipe.simulate, workers=2)  # pipe.simulate is a SimOptions
        else:
            raise UserError(f"dataset folder {root} not found; pass --root or set {pipe.root_env_var()} "
                            f"(get the data: {pipe.dataset.source})")
    adapter = get_adapter(pipe.dataset.adapter)
    adapter.resolve(pipe, root)
    if manifest is not None:
        return root, read_manifest(Path(manifest), root, extra_roots)
    default = root / "manifest.parquet"
    if default.is_file():
        rows = read_manifest(default, root, extra_roots)
        if adapter.walk_is_cheap:  # metadata only: a manifest older than the dataset (collect extended it) is refused
            check_current(rows, adapter.walk(root), default)
        return root, rows
    rows = pipeline_splits(pipe, adapter, adapter.walk(root))
    return root, validate_rows(rows, str(root), root, extra_roots)


def check_current(rows: list[dict], walked: list[dict], path: Path) -> None:
    """A manifest found in the dataset's folder must list what the dataset holds now: a sample the walk
    finds that it does not list (or one it lists that is gone) means it was written before the data
    changed, and using it would leave samples out silently."""
    have, now = {r["sample_id"] for r in rows}, {r["sample_id"] for r in walked}
    new, gone = sorted(now - have), sorted(have - now)
    if new or gone:
        what = (f"{len(new)} samples it does not list (e.g. {new[0]})" if new else "") + \
               (" and " if new and gone else "") + (f"{len(gone)} listed samples are gone (e.g. {gone[0]})" if gone else "")
        raise UserError(f"{path}: out of date: the dataset now has {what}; rewrite it with `thinkjepa-cache manifest "
                        f"--out {path}` (or delete it to split the dataset afresh)")


def pipeline_splits(pipe, adapter, rows: list[dict], ratios: dict[str, float] | None = None, seed: int | None = None
                    ) -> list[dict]:
    """The pipeline's split of walked rows: its [split] method, else the adapter's own."""
    sp = pipe.split
    ratios = ratios or {"train": sp.train, "val": sp.val, "test": sp.test}
    seed = sp.seed if seed is None else seed
    if sp.method:
        return release_split(rows, sp.method, ratios["train"], seed, sp.subset)
    return assign_splits(rows, ratios, seed, adapter.split_by)
