"""The release side by side: a checkpoint written by the release's own code, imported as documented, and
its predictions against the release's own forward on the same store samples.

    RELEASE_DIR=/path/to/ThinkJEPA python benchmarks/release_side_by_side.py

RELEASE_DIR is a checkout of the release (GGQQWang/ThinkJEPA, the v1 trainer `cache_train/thinker_train.py`);
nothing of it is copied here: this script imports it from that folder at run time. Three packages its
modules import only for data loading and drawing (decord, cv2, einops) are inert stand-ins; timm's `drop_path` is given as its definition (identity at eval). At small sizes (latent width
16, predictor width 48, depth 4, 4 heads, VLM width 24, 3 stored VLM layers, 16 + 16 frames of 2 tokens, so
frames > tokens per frame) it
  1. parses the release's own argument parser with its README's training flags (and, second, its
     experiment suite's: `--trajmode traj --joint_pred`), builds its predictor and head as its trainer
     does, opens the gates, and saves them with its own `save_training_checkpoint`;
  2. imports that file with `thinkjepa-train import-release CKPT --out RUN --store STORE --profile
     release-v1` and nothing else (the layers, head input and windows come from the stored args); a
     control row imports one with `--set layers=all`, what the importer did before it read the args;
  3. runs the release's forward (its cache loader on .npz files written from the store, its guidance
     selection, its predictor and head, as its trainer's loop calls them; its eval-time attention
     dropout, a v1 bug, set to 0) and ours through `Run.open`,
     one sample at a time and batched, and prints the max abs difference of the predicted latents and
     trajectories. docs/release.md has the last run's figures.
"""

from __future__ import annotations

import ast
import importlib.abc
import importlib.machinery
import os
import subprocess
import sys
import tempfile
import types
from pathlib import Path

import numpy as np
import torch

README_FLAGS = ["--epochs", "50", "--predictor", "thinkjepa", "--backbone", "vjepa", "--optimize_together_downstream",
                "--seed", "42", "--train_ratio", "0.9", "--split_seed", "42", "--train_batch_size", "16",
                "--test_batch_size", "16", "--past_T", "16", "--future_T", "16", "--temporal_stride", "1",
                "--camera_mode", "auto", "--thinkjepa_vlm_source", "both", "--thinkjepa_vlm_layer_selector", "last",
                "--thinkjepa_vlm_cond_mode", "film", "--lr", "1e-3", "--lr_pred", "1e-4", "--use_npz_cache",
                "--skip_vjepa"]
# (release trainer flags, extra import-release flags); the last row is the control: the README's
# checkpoint imported with every stored layer, as the importer did before it read the args.
RUNS = {"README flags + --trajmode traj": (README_FLAGS + ["--trajmode", "traj"], []),
        "the suite's (+ --joint_pred)": (README_FLAGS + ["--trajmode", "traj", "--joint_pred"], []),
        "the suite's, --thinkjepa_vlm_layer_selector all": (README_FLAGS + ["--trajmode", "traj", "--joint_pred",
                                                                            "--thinkjepa_vlm_layer_selector", "all"], []),
        "control: README flags, imported with --set layers=all": (README_FLAGS + ["--trajmode", "traj"],
                                                                   ["--set", "layers=all"])}
W, DEPTH, HEADS, D, DC = 48, 4, 4, 16, 24


class _Inert:
    """Stand-in for a data-loading or drawing package (import-time defaults call into them): every
    attribute and call gives another stand-in. The side by side never reaches that code; anything it
    computed would not be a tensor and would fail the comparison."""

    def __init__(self, *a, **k):
        pass

    def __call__(self, *a, **k):
        return _Inert()

    def __getattr__(self, name):
        return _Inert()


class _StandIn(types.ModuleType):
    __path__: list = []

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Inert()


class _StandIns(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    NAMES = {"decord", "cv2", "einops"}

    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in self.NAMES:
            return importlib.machinery.ModuleSpec(name, self, is_package=True)
        if name in ("timm", "timm.layers"):
            return importlib.machinery.ModuleSpec(name, self, is_package=True)
        return None

    def create_module(self, spec):
        return types.ModuleType(spec.name) if spec.name.startswith("timm") else _StandIn(spec.name)

    def exec_module(self, module):
        if module.__name__ == "timm.layers":
            def drop_path(x, drop_prob: float = 0.0, training: bool = False, scale_by_keep: bool = True):
                if drop_prob == 0.0 or not training:
                    return x
                keep = 1 - drop_prob
                mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
                return x * mask / keep if scale_by_keep else x * mask
            module.drop_path = drop_path


def release_modules(root: Path):
    """The release's trainer module, imported from its checkout."""
    sys.meta_path.insert(0, _StandIns())
    os.environ.setdefault("VJEPA2_ROOT", str(root / "vjepa2"))
    sys.path[:0] = [str(root), str(root / "cache_train"), str(root / "vjepa2")]
    import cache_train.thinker_train as rt

    return rt


def release_args(rt, argv: list[str]):
    """The release's own parser (the body of its `if __name__ == "__main__":`), run on argv; returns the
    namespace its `main(args)` would get."""
    tree = ast.parse(Path(rt.__file__).read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test))
    captured = []
    ns = dict(vars(rt), main=captured.append, shutdown_distributed_runtime=lambda *a, **k: None)
    old = sys.argv
    sys.argv = ["thinker_train.py", *argv]
    try:
        exec(compile(ast.Module(body=block.body, type_ignores=[]), rt.__file__, "exec"), ns)
    finally:
        sys.argv = old
    return captured[0]


def write_release_checkpoint(rt, args, path: Path, frames: int, tokens: int, joints: int, seed: int):
    """The release's predictor and head as its trainer builds them (small sizes), gates opened, saved
    with its own save_training_checkpoint."""
    from functools import partial

    torch.manual_seed(seed)
    predictor = rt.CortexGuidedVideoPredictor(
        img_size=(tokens, 1), patch_size=1, num_frames=frames, tubelet_size=1, embed_dim=D, predictor_embed_dim=W,
        depth=DEPTH, num_heads=HEADS, mlp_ratio=4.0, drop_rate=0.1, attn_drop_rate=0.0, drop_path_rate=0.1,
        norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), init_std=0.02, uniform_power=False, use_mask_tokens=True,
        num_mask_tokens=2, zero_init_mask_tokens=True, use_silu=False, wide_silu=True,
        use_activation_checkpointing=False, return_all_tokens=False, chop_last_n_tokens=0, use_rope=True,
        use_vlm_merge=True, vlm_cond_mode="film", vlm_old_dim=DC, vlm_new_dim=DC)
    head = rt.TrajectoryReadoutMLP(d=D, n_tokens=tokens, out_dims=joints * 3, mlp_hidden=D, downsample=args.joint_pred)
    with torch.no_grad():
        predictor.guidance_layer_scale.normal_(0, 0.5)  # open the gates so guidance changes the output
        for t in predictor.query_templates:
            t.normal_(0, 0.5)
    opt = torch.optim.AdamW(head.parameters(), lr=args.lr)
    opt_pred = torch.optim.AdamW(predictor.parameters(), lr=args.lr_pred)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[args.epochs // 3, 2 * args.epochs // 3], gamma=0.1)
    rt.save_training_checkpoint(path, 3, head, opt, {"epoch": 3, "ade": 0.1}, predictor=predictor,
                                optimizer_pred=opt_pred, scheduler=sched, scaler=None, args=args)
    for layer in predictor.rollout_layers:  # v1 applies SDPA dropout even in eval mode (REFERENCE 4b):
        layer.attn.proj_drop_prob = 0.0     # a bug we do not reproduce, so its forward is made deterministic
    return predictor.eval(), head.eval()


def npz_cache(store, rows: np.ndarray, folder: Path) -> list[str]:
    """One v1-layout .npz per sample (`vlm_old` [L, 1, S, Dc], `vlm_new` [L, 1, A, Dc], `token_ids`) from
    the store's stored VLM tokens, for the release's own cache loader."""
    paths = []
    for i in rows:
        i = int(i)
        n_enc, n_ar = int(store.read("vlm/enc_len", i)), int(store.read("vlm/ar_len", i))
        enc = store.read("vlm/enc", i)[:, :n_enc].astype(np.float32)  # [L, S, Dc]
        ar = store.read("vlm/ar", i)[:, :n_ar].astype(np.float32)  # [L, A, Dc]
        p = folder / f"s{i}.npz"
        np.savez(p, vlm_old=enc[:, None], vlm_new=ar[:, None], token_ids=np.arange(n_ar + 1, dtype=np.int32))
        paths.append(str(p))
    return paths


def release_forward(rt, args, predictor, head, store, rows, folder: Path, fps: int):
    """The release's forward as its trainer's thinkjepa branch calls it: latents [B, Tf, P', D] in its
    frames view and camera-frame joints [B, Tf, J, 3]."""
    past = torch.from_numpy(np.stack([store.read("vjepa/past", int(i)) for i in rows]).astype(np.float32))
    future = torch.from_numpy(np.stack([store.read("vjepa/future", int(i)) for i in rows]).astype(np.float32))
    clip = torch.cat([past, future], dim=1)  # [B, steps, P, D]
    b, s, p, d = clip.shape
    feats = clip.reshape(b, s * fps, p // fps, d)  # the release's [B, frames, P/fps, D] view
    (p0, p1), (f0, f1) = rt.split_context_and_future_windows(feats.shape[1], args.past_T, args.future_T)
    x_seq = rt.flatten_temporal_patch_tokens(feats[:, :p1 + (f1 - f0)].contiguous())
    P_ = feats.shape[2]
    idx_ctx = rt.build_temporal_patch_indices(P_, 0, p1 - p0)
    idx_tgt = rt.build_temporal_patch_indices(P_, p1 - p0, p1 - p0 + f1 - f0)
    masks_x = rt.repeat_indices_for_batch(idx_ctx.long(), b, device=x_seq.device)
    masks_y = rt.repeat_indices_for_batch(idx_tgt.long(), b, device=x_seq.device)
    x_ctxt = x_seq.gather(dim=1, index=masks_x.unsqueeze(-1).expand(-1, -1, d))
    extras = rt.load_thinker_guidance_from_npz_batch(npz_list=npz_cache(store, rows, folder), device="cpu",
                                                     pad_old_to=args.vlm_pad_old_to, pad_new_to=args.vlm_pad_new_to)
    extras = rt.apply_guidance_ablation_policy(extras, args)
    ext = rt.build_thinkjepa_guidance_inputs(extras=extras, args=args, device="cpu")
    with torch.no_grad():
        y = predictor(x_ctxt, masks_x, masks_y, ext=ext).view(b, f1 - f0, P_, d)
        task_in = torch.cat([feats[:, p0:p1], y], dim=1) if args.joint_pred else y
        traj = rt.predict_trajectory_from_latents(head, task_in)
    return y, traj.view(b, f1 - f0, -1, 3)


def ours(run: Path, rows: np.ndarray, fps: int):
    """Our imported run's predicted latents (in the release's frames view) and camera-frame joints, read
    through the trainer's own data path."""
    from thinkjepa_train.training.compute import to_device
    from thinkjepa_train.data.samples import make_loader
    from thinkjepa_train.run.trained import Run

    r = Run.open(run)
    model, data, cfg = r.model, r.data, r.config
    loader, _ = make_loader(data.dataset("test", indices=rows), cfg, shuffle=False, batch_size=len(rows),
                            device=torch.device("cpu"))
    (batch,) = list(loader)
    batch = to_device(batch, torch.device("cpu"))
    with torch.no_grad():
        out = model.eval()(batch)
    lat = out["future_hat"]  # [B, tf, P, D]
    b, t, p, d = lat.shape
    return lat.float().reshape(b, t * fps, p // fps, d), out["traj"].float()


def main() -> None:
    root = os.environ.get("RELEASE_DIR")
    if not root or not (Path(root) / "cache_train" / "thinker_train.py").is_file():
        sys.exit("set RELEASE_DIR to a checkout of the release (GGQQWang/ThinkJEPA): it needs cache_train/thinker_train.py")
    rt = release_modules(Path(root))
    from thinkjepa_cache.store import Store
    from thinkjepa_train.data.synthetic import write_synthetic_store

    tmp = Path(tempfile.mkdtemp(prefix="release-side-by-side-"))
    store_path = write_synthetic_store(tmp / "store.zarr", n=10, past_steps=8, future_steps=8, grid=2, dim=D, vlm_dim=DC,
                                       layers=(0, 4, 8), enc_tokens=12, ar_tokens=6, joints=4, task="trajectory")
    store = Store.open(store_path)
    fps = store.header.frames_per_step
    rows = np.arange(8, 10)  # the test split's samples
    frames = 2 * 8 * fps
    print(f"store: 8 + 8 steps of {store.header.dims.patches} tokens = {frames} frames of "
          f"{store.header.dims.patches // fps} tokens in the release's view; predictor {W}/{DEPTH}/{HEADS}, "
          f"latent {D}, VLM {DC} x {len(store.header.layers)} layers")
    print(f"| args | samples | latents max abs | trajectories max abs | largest output |")
    print(f"| --- | --- | --- | --- | --- |")
    for k, (name, (argv, extra)) in enumerate(RUNS.items()):
        args = release_args(rt, argv)
        ckpt = tmp / f"ckpt-{k}" / "ckpt_best.pt"
        predictor, head = write_release_checkpoint(rt, args, ckpt, frames, store.header.dims.patches // fps, 4, seed=k)
        run = tmp / f"run-{k}"
        res = subprocess.run([sys.executable, "-m", "thinkjepa_train", "import-release", str(ckpt), "--out", str(run),
                              "--store", store_path, "--profile", "release-v1", "--heads", str(HEADS), *extra],
                             capture_output=True, text=True)
        if res.returncode != 0:
            sys.exit(f"import-release failed: {res.stderr.strip()}")
        for label, chunk in (("one at a time", [[r] for r in rows]), ("batched", [list(rows)])):
            dl = dt = big = 0.0
            for part in chunk:
                part = np.asarray(part)
                y_rel, t_rel = release_forward(rt, args, predictor, head, store, part, tmp, fps)
                y_our, t_our = ours(run, part, fps)
                dl = max(dl, (y_rel - y_our).abs().max().item())
                dt = max(dt, (t_rel - t_our).abs().max().item())
                big = max(big, y_rel.abs().max().item(), t_rel.abs().max().item())
            print(f"| {name} | {label} | {dl:.1e} | {dt:.1e} | {big:.2f} |")


if __name__ == "__main__":
    main()
