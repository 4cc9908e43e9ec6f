"""The parity matrix: fit, eval, predict and rollout over every task and guidance form, hashed, so a
refactor that should change nothing can be shown to change nothing, bit for bit.

    python benchmarks/parity.py --out parity.json                    # record (e.g. before a refactor)
    python benchmarks/parity.py --out after.json --compare parity.json  # record again and compare

Each configuration is fitted from a synthetic store in the real stage-one format (thinkjepa_train.data.synthetic)
through the CLI itself (in process), then evaluated, predicted and rolled out where the task has it. What is
hashed: every checkpoint tensor (best and last), every number in eval/rollout JSON (wall times left out),
the predictions' Parquet columns. Prints one line per configuration and, with --compare, the count that
differ (0 is the claim). One thread, so the float reductions are the same from run to run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

CONFIGS = {  # name: (task, fit flags)
    "contact-film": ("contact", []),
    "contact-xattn": ("contact", ["--conditioning", "xattn"]),
    "contact-adaln": ("contact", ["--conditioning", "adaln"]),
    "contact-none": ("contact", ["--conditioning", "none"]),
    "contact-vlm-only": ("contact", ["--model", "vlm-only"]),
    "contact-vlm-mlp": ("contact", ["--model", "vlm-mlp"]),
    "contact-persistence": ("contact", ["--model", "persistence"]),
    "contact-batch-mean": ("contact", ["--guidance-batch-mean"]),
    "contact-enc-tanh": ("contact", ["--sources", "enc", "--guidance-init", "tanh-gate", "--layers", "last"]),
    "trajectory-release-v1": ("trajectory", ["--config", "release-v1"]),
    "trajectory-release-v2": ("trajectory", ["--config", "release-v2"]),
    "trajectory-film": ("trajectory", []),
    "trajectory-none": ("trajectory", ["--conditioning", "none"]),
    "trajectory-adaln": ("trajectory", ["--conditioning", "adaln"]),
    "trajectory-head-release": ("trajectory", ["--head", "release", "--head-input", "future", "--head-detach"]),
    "trajectory-persistence": ("trajectory", ["--model", "persistence"]),
    "rollout-film": ("rollout", []),
    "rollout-none": ("rollout", ["--conditioning", "none"]),
    "rollout-xattn": ("rollout", ["--conditioning", "xattn"]),
    "rollout-predict-change": ("rollout", ["--predict-change"]),
}
SMALL = ["--epochs", "2", "--dim", "32", "--depth", "2", "--heads", "2", "--batch-size", "8", "--log-every", "1000"]
SKIP_KEYS = {"seconds", "wall_s", "time", "run", "store", "samples_per_s", "elapsed_s"}


def digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def numbers(obj):
    """The JSON's content without paths and wall times (what must not change)."""
    if isinstance(obj, dict):
        return {k: numbers(v) for k, v in obj.items() if k not in SKIP_KEYS and not k.endswith("_s")}
    if isinstance(obj, list):
        return [numbers(v) for v in obj]
    return obj


def tensors(path: Path) -> str:
    from safetensors.torch import load_file

    h = hashlib.sha256()
    for k, v in sorted(load_file(path).items()):
        h.update(k.encode())
        h.update(v.contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def parquet(path: Path) -> str:
    import pyarrow.parquet as pq

    t = pq.read_table(path)
    return digest({c: t.column(c).to_pylist() for c in t.column_names})


def cli(args: list[str]) -> None:
    import typer

    from thinkjepa_train.cli import app

    typer.main.get_command(app).main(args, standalone_mode=False)


def run_one(name: str, task: str, flags: list[str], stores: dict, work: Path) -> dict:
    out = work / name
    cli(["fit", "--store", stores[task], "--out", str(out), *SMALL, *flags])
    row = {f"ckpt:{p.stem}": tensors(p) for p in sorted(out.glob("*.safetensors"))}
    cli(["eval", "--run", str(out), "--split", "test", "--no-trackers"])
    row["eval"] = digest(numbers(json.loads((out / "eval-test.json").read_text())))
    cli(["predict", "--run", str(out), "--split", "test"])
    row["predict"] = parquet(out / "predictions-test.parquet")
    if "--model" not in flags or flags[flags.index("--model") + 1] in ("jepa", "vlm-only"):
        cli(["rollout", "--run", str(out), "--split", "test", "--horizons", "2,4", "--no-trackers"])
        row["rollout"] = digest(numbers(json.loads((out / "rollout-test.json").read_text())))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--compare", type=Path)
    ap.add_argument("--only", nargs="*", help="configuration names (default: all)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    from thinkjepa_train.data.synthetic import write_synthetic_store

    result = {}
    with tempfile.TemporaryDirectory(prefix="thinkjepa-parity-") as tmp:
        work = Path(tmp)
        stores = {t: write_synthetic_store(work / f"{t}.zarr", n=32, task=t, action_dim=4 if t == "rollout" else 0)
                  for t in ("contact", "trajectory", "rollout")}
        for name, (task, flags) in CONFIGS.items():
            if a.only and name not in a.only:
                continue
            result[name] = run_one(name, task, flags, stores, work)
            print(f"{name:<26} " + " ".join(f"{k}={v[:8]}" for k, v in result[name].items()), flush=True)
    a.out.write_text(json.dumps(result, indent=1, sort_keys=True))
    if a.compare:
        before = json.loads(a.compare.read_text())
        differ = [f"{n}:{k}" for n in result for k in result[n] if before.get(n, {}).get(k) != result[n][k]]
        missing = [n for n in before if n not in result and not a.only]
        print(f"parity: {len(result)} configurations, {sum(len(r) for r in result.values())} hashes, "
              f"{len(differ)} differ{': ' + ', '.join(differ) if differ else ''}"
              f"{'; not run: ' + ', '.join(missing) if missing else ''}")
        sys.exit(1 if differ else 0)


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
