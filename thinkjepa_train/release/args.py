"""How a release checkpoint was trained, read from its own `args` (vars of the release trainer's argparse
namespace, saved in every ckpt_*.pt) and turned into our run options, so an imported run predicts what
the release predicts (docs/release.md, "What the checkpoint's args set").

Every argument the release's trainer (GGQQWang/ThinkJEPA `cache_train/thinker_train.py`) parses is in one
of three tables: those that set a run option, those whose values we reproduce only as the release's
defaults (any other value is refused with one line naming it), and those that change nothing a model
computes (paths, loaders, logging). An argument in none of them is refused too: we cannot know what it did.
"""

from __future__ import annotations

from thinkjepa_cache.infra.errors import UserError
from thinkjepa_cache.store.header import StoreHeader

# The release parser's defaults for what a checkpoint's args may leave out (older checkpoints).
DEFAULTS = {
    "predictor": "thinkjepa", "task": "trajectory", "trajmode": "track", "backbone": "vjepa", "past_T": 32, "future_T": 32,
    "temporal_stride": 1, "thinkjepa_use_vlm_merge": True, "thinkjepa_use_cache_ext": True,
    "thinkjepa_direct_vit_condition": False, "thinkjepa_vlm_source": "both", "thinkjepa_vlm_layer_selector": "last",
    "thinkjepa_vlm_layer_index": -1, "thinkjepa_vlm_cond_mode": "film", "thinkjepa_drop_thinking_tokens": False,
    "vlm_pad_old_to": 480, "vlm_pad_new_to": 15, "zero_visual_input": False, "joint_pred": False, "ref_mode": "none",
    "epochs": 200, "train_batch_size": 8, "lr": 1e-3, "lr_pred": 1e-4, "seed": 42, "lambda_pred": 1.0,
    "lambda_task": 1.0, "grad_accum": 1,
}
# The predictor of a checkpoint is the release's thinkjepa one whatever its args say: `predictor`
# defaults to "none" in the parser, but a checkpoint without that predictor's weights is refused earlier.

# Arguments we reproduce only at one value: (value, why another one is not reproduced).
FIXED = {
    "predictor": ("thinkjepa", "only the release's ThinkJEPA predictor (CortexGuidedVideoPredictor) is imported"),
    "task": ("trajectory", "only the trajectory head is imported"),
    "trajmode": ("traj", "trajmode 'track' (the parser's default) puts the queries at the context positions and "
                         "feeds the future latents in: a reconstruction of the clip, not a forecast; thinkjepa "
                         "forecasts only (train the release with --trajmode traj)"),
    "backbone": ("vjepa", "only V-JEPA latents are stored"),
    "temporal_stride": (1, "the store's latents are every tubelet; a strided run sees other frames"),
    "thinkjepa_vlm_cond_mode": ("film", "the importer maps the release's FiLM modules only"),
    "thinkjepa_drop_thinking_tokens": (False, "the release's position and id rules for dropped thinking tokens "
                                              "are not reproduced (ours: --drop-tokens)"),
    "ref_mode": ("none", "it adds the ground-truth future reference joints to the prediction"),
    "thinkjepa_use_cache_ext": (True, "without the cached VLM features the guidance modules read nothing"),
}

# Arguments that change nothing the imported model computes: where data lives, loaders, logging,
# visualisation, resumption, DDP, AMP, dims read from the weight shapes, and the thinking-token rules
# that only apply with thinkjepa_drop_thinking_tokens (refused above).
NO_EFFECT = {
    "data_dir", "num_episodes", "output_mp4", "output_dir", "results_md", "ddp", "auto_resume", "resume_ckpt", "no_amp",
    "skip_nonfinite_loss", "debug", "vjepa_predictor", "anomaly_stride", "anomaly_threshold", "frame_gt_dir",
    "optimize_together_downstream", "camera_mode", "use_npz_cache", "cache_dir", "test_cache_dir",
    "preload_cache_to_memory", "skip_vjepa", "shards", "shards_id", "train_ratio", "split_seed", "no_split_shuffle",
    "num_workers", "pin_memory", "persistent_workers", "prefetch_factor", "ddp_find_unused_parameters",
    "test_batch_size", "train_manifest", "test_manifest", "no_fast_hdf5_index", "thinkjepa_vlm_old_dim",
    "thinkjepa_vlm_new_dim", "thinkjepa_think_start_ids", "thinkjepa_think_end_ids", "thinkjepa_think_drop_ids",
    "thinkjepa_think_token_pad_id", "thinkjepa_think_prefix_open", "thinkjepa_think_drop_prefix_len",
    "thinkjepa_think_drop_suffix_len", "thinkjepa_zero_dropped_think_tokens", "thinkjepa_verbose", "max_visual_batches",
    "temporal_causal_attn",  # parsed, never read by the thinkjepa predictor (REFERENCE 4b)
}

# Arguments that set a run option (read in `options_from_args`).
SETS = {
    "past_T", "future_T", "thinkjepa_use_vlm_merge", "thinkjepa_direct_vit_condition", "thinkjepa_vlm_source",
    "thinkjepa_vlm_layer_selector", "thinkjepa_vlm_layer_index", "vlm_pad_old_to", "vlm_pad_new_to", "zero_visual_input",
    "joint_pred", "epochs", "train_batch_size", "lr", "lr_pred", "seed", "lambda_pred", "lambda_task", "grad_accum",
}

SOURCES = {"both": ["enc", "ar"], "old": ["enc"], "new": ["ar"]}


def refuse(name: str, value, why: str):
    raise UserError(f"release checkpoint: args.{name} = {value!r} is not reproduced: {why}")


def options_from_args(raw: dict, profile: str, header: StoreHeader, ignore: set[str] = frozenset()) -> dict:
    """Our run options for a checkpoint whose trainer ran with `raw` args, over a store with `header`."""
    for name in sorted(ignore):
        if name not in raw:
            raise UserError(f"--ignore-arg {name}: the checkpoint has no arg {name!r} (a typo?)")
        if name in FIXED or name in NO_EFFECT or name in SETS:
            raise UserError(f"--ignore-arg {name}: this importer knows {name!r} and reads it; --ignore-arg is for args it does not know")
    unknown = sorted(set(raw) - set(FIXED) - NO_EFFECT - SETS - set(ignore))
    if unknown:
        raise UserError(f"release checkpoint: args {unknown} are not known to this importer (a newer release?); "
                        "pass --ignore-arg NAME for each once you know it changes nothing the model computes")
    args = {**DEFAULTS, **{k: v for k, v in raw.items() if k not in ignore}}
    for name, (want, why) in FIXED.items():
        if args[name] != want:
            refuse(name, args[name], why)
    merge = bool(args["thinkjepa_use_vlm_merge"]) and not args["thinkjepa_direct_vit_condition"]
    out: dict = {}
    if not merge:
        out["conditioning"] = "none"
    else:
        if args["thinkjepa_vlm_source"] not in SOURCES:
            refuse("thinkjepa_vlm_source", args["thinkjepa_vlm_source"], "with the VLM merge on, a source must be "
                   "both, old or new")
        out["conditioning"] = "film"
        out["sources"] = SOURCES[args["thinkjepa_vlm_source"]]
        out["layers"] = layer_choice(args["thinkjepa_vlm_layer_selector"], int(args["thinkjepa_vlm_layer_index"]),
                                     list(header.layers))
        pad_new = int(args["vlm_pad_new_to"])
        if header.dims.ar_tokens > pad_new and "ar" in out["sources"]:
            refuse("vlm_pad_new_to", pad_new, f"the store holds up to {header.dims.ar_tokens} generated-token states "
                   "and the release would cut them; build with a smaller max_new_tokens")
        # v1 truncates the prefill to vlm_pad_old_to tokens; v2 pads to it and refuses a longer one
        out["enc_tokens"] = int(args["vlm_pad_old_to"]) if profile == "release-v1" else 0
    if args["zero_visual_input"]:
        if not merge:
            refuse("zero_visual_input", True, "with no VLM merge the model would see nothing")
        out["model"] = "vlm-only"
    out.update(windows(int(args["past_T"]), int(args["future_T"]), header))
    out["head_input"] = "all" if args["joint_pred"] else "future"
    out.update({"epochs": int(args["epochs"]), "batch_size": int(args["train_batch_size"]), "head_lr": float(args["lr"]),
                "lr": float(args["lr_pred"]), "seed": int(args["seed"]), "latent_weight": float(args["lambda_pred"]),
                "task_weight": float(args["lambda_task"]), "grad_accum": int(args["grad_accum"])})
    return out


def layer_choice(selector: str, index: int, stored: list[int]) -> str:
    """The release's `select_pyramid_guidance_tensor` as our --layers: last, mid (L // 2), all, or one index
    (negative from the end, clamped to the stored levels)."""
    if selector in ("last", "mid", "all"):
        return selector
    if selector != "index":
        refuse("thinkjepa_vlm_layer_selector", selector, "it must be last, mid, index or all")
    j = index if index >= 0 else len(stored) + index
    return str(stored[max(0, min(len(stored) - 1, j))])


def windows(past_T: int, future_T: int, header: StoreHeader) -> dict:
    """past_T / future_T (frames of the release's [frames, P/2] view) as our steps: the release observes
    frames [0, past_T) and predicts [past_T, past_T + future_T) of the clip, so its context must be the
    store's whole observed window."""
    fps, tp_all, tf_all = header.frames_per_step, header.dims.past_steps, header.dims.future_steps
    frames = (tp_all + tf_all) * fps
    past_T = min(past_T, frames)
    future_T = min(future_T, frames - past_T)
    if past_T != tp_all * fps:
        refuse("past_T", past_T, f"the store observes {tp_all * fps} frames and the release's context starts at "
               "the clip's first frame, so its context must be all of them")
    if future_T <= 0 or future_T % fps:
        refuse("future_T", future_T, f"a forecast must be a positive multiple of {fps} frames (one tubelet)")
    return {"past_steps": 0, "future_steps": future_T // fps}
