"""A release checkpoint's own training args set the imported run's options (release_args), the release's
rotary positions at any frame/token count, and plain error lines. Unit tier: headers in memory, no store."""

from __future__ import annotations

import pytest
import torch

from thinkjepa_cache.infra.errors import UserError, describe, plain
from thinkjepa_cache.store import StoreDims, StoreHeader
from thinkjepa_train.models.predictor import token_positions
from thinkjepa_train.release.args import DEFAULTS, FIXED, NO_EFFECT, SETS, options_from_args

pytestmark = pytest.mark.unit

# the release README's training flags as its parser stores them (vars(args)), with --trajmode traj
README = {**DEFAULTS, "predictor": "thinkjepa", "trajmode": "traj", "epochs": 50, "train_batch_size": 16, "past_T": 4,
          "future_T": 4, "use_npz_cache": True, "skip_vjepa": True, "optimize_together_downstream": True,
          "data_dir": "/data/part2", "cache_dir": "/data/part2", "output_dir": "out", "num_workers": 4}


def header(layers=(0, 4, 8, 12), ar_tokens: int = 6, past_steps: int = 2, future_steps: int = 2) -> StoreHeader:
    dims = StoreDims(past_steps, future_steps, 4, 32, len(layers), 16, 12, ar_tokens, 2 * past_steps, 2 * future_steps,
                     2 * past_steps)
    return StoreHeader("synthetic", "trajectory", dims, 8, 8, tuple(layers), "Describe this video.", {}, {}, {})


def refused(args: dict, profile: str = "release-v1", **kw) -> str:
    with pytest.raises(UserError) as e:
        options_from_args(args, profile, header(**kw))
    line = str(e.value)
    assert len(line.splitlines()) == 1
    return line


def test_the_readme_and_suite_args_set_layers_head_input_windows_and_training():
    opts = options_from_args(README, "release-v1", header())
    assert opts["layers"] == "last" and opts["sources"] == ["enc", "ar"] and opts["conditioning"] == "film"
    assert opts["head_input"] == "future"  # no --joint_pred: the head reads the predicted frames only
    assert (opts["past_steps"], opts["future_steps"]) == (0, 2)  # 4 + 4 frames = the store's 2 + 2 steps of 2 frames
    assert opts["enc_tokens"] == 480  # v1 keeps the first vlm_pad_old_to prefill tokens
    assert (opts["epochs"], opts["batch_size"], opts["head_lr"], opts["lr"], opts["seed"]) == (50, 16, 1e-3, 1e-4, 42)
    suite = options_from_args({**README, "joint_pred": True}, "release-v2", header())
    assert suite["head_input"] == "all" and suite["enc_tokens"] == 0  # v2 pads, never cuts


@pytest.mark.parametrize("selector,index,want", [("mid", -1, "mid"), ("all", -1, "all"), ("index", -1, "12"),
                                                 ("index", 1, "4"), ("index", 99, "12"), ("index", -9, "0")])
def test_layer_selector_is_the_releases(selector, index, want):
    args = {**README, "thinkjepa_vlm_layer_selector": selector, "thinkjepa_vlm_layer_index": index}
    assert options_from_args(args, "release-v1", header())["layers"] == want


def test_streams_merge_and_vlm_only():
    assert options_from_args({**README, "thinkjepa_vlm_source": "old"}, "release-v1", header())["sources"] == ["enc"]
    assert options_from_args({**README, "thinkjepa_vlm_source": "new"}, "release-v1", header())["sources"] == ["ar"]
    off = options_from_args({**README, "thinkjepa_use_vlm_merge": False}, "release-v1", header())
    assert off["conditioning"] == "none" and "layers" not in off
    assert options_from_args({**README, "zero_visual_input": True}, "release-v1", header())["model"] == "vlm-only"


@pytest.mark.parametrize("name,value,says", [
    ("trajmode", "track", "reconstruction of the clip, not a forecast"),
    ("ref_mode", "right", "ground-truth future reference joints"),
    ("predictor", "official", "only the release's ThinkJEPA predictor"),
    ("temporal_stride", 2, "strided"),
    ("thinkjepa_vlm_cond_mode", "crossattn", "FiLM modules only"),
    ("thinkjepa_drop_thinking_tokens", True, "not reproduced"),
    ("past_T", 2, "its context must be all of them"),
    ("future_T", 3, "multiple of 2 frames"),
])
def test_values_we_do_not_reproduce_are_one_line_naming_them(name, value, says):
    line = refused({**README, name: value})
    assert f"args.{name} = {value!r}" in line and says in line, line


def test_the_parsers_default_trajmode_is_refused_and_a_short_ar_pad_too():
    args = {k: v for k, v in README.items() if k != "trajmode"}  # left out: the parser's default, track
    assert "args.trajmode = 'track'" in refused(args)
    assert "args.vlm_pad_new_to = 4" in refused({**README, "vlm_pad_new_to": 4})  # the store holds 6 states


def test_unknown_args_are_refused_unless_ignored():
    line = refused({**README, "new_switch": 1})
    assert "['new_switch']" in line and "--ignore-arg" in line
    assert options_from_args({**README, "new_switch": 1}, "release-v1", header(), {"new_switch"})["layers"] == "last"


def test_every_release_argument_has_one_home():
    """The tables do not overlap and cover the defaults the importer assumes."""
    tables = [set(FIXED), NO_EFFECT, SETS]
    assert all(not (a & b) for i, a in enumerate(tables) for b in tables[i + 1:])
    assert set(DEFAULTS) <= set(FIXED) | SETS


def test_release_v1_positions_when_frames_outnumber_tokens_per_frame():
    """v1's rotary code splits the flat index n by P^2 tokens a 'frame' and P a 'row' (grid_size = P): with
    3 frames of 2 tokens (frames > tokens per frame), n = 0..5 -> (n // 4, n % 4 // 2, n % 2)."""
    d, h, w = token_positions(3, (1, 2), "flat-v1")
    assert d.tolist() == [0, 0, 0, 0, 1, 1] and h.tolist() == [0, 0, 1, 1, 0, 0] and w.tolist() == [0, 1, 0, 1, 0, 1]
    d, h, w = token_positions(16, (2, 4), "flat-v1")  # 16 frames of 8 tokens: frames 8..15 move to depth 1
    t = torch.arange(128.0) // 8
    assert torch.equal(d, t // 8) and torch.equal(h, t % 8) and torch.equal(w, torch.arange(128.0) % 8)
    d2, h2, w2 = token_positions(16, (2, 4), "flat-v2")
    assert torch.equal(d2, t) and torch.equal(h2, torch.arange(128.0) % 8) and (w2 == 0).all()


def test_error_lines_carry_no_terminal_codes():
    bold = "\x1b[1mWeights only load failed\x1b[0m: \x1b]8;;https://x\x07link\x1b]8;;\x07"
    assert plain(bold) == "Weights only load failed: link"
    assert "\x1b" not in plain(describe(UserError(bold))[1])
