"""The zero-shot prompt-only baseline: answer parsing, interpolation, scoring, and the CLI end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from thinkjepa_cache.build.prompt_baseline import interpolate, parse_waypoints, score

from datautil import egodex_episode, small_pipeline

pytestmark = pytest.mark.integration


def test_answers_parse_after_the_thinking_span_and_bad_ones_do_not():
    good = '<think>maybe {"right": [[9, 9, 9]]}</think> Sure: {"right": [[0, 0, 0], [1, 0, 0]], "left": [[0, 1, 0], [0, 1, 2]]}'
    way = parse_waypoints(good, 2)
    np.testing.assert_array_equal(way, [[[0, 0, 0], [1, 0, 0]], [[0, 1, 0], [0, 1, 2]]])
    for bad in ("no json here", '{"right": [[0, 0, 0]], "left": [[0, 0, 0]]}',  # one waypoint, two asked
                '{"right": [[0, 0, "x"], [1, 1, 1]], "left": [[0, 0, 0], [1, 1, 1]]}', '{"right": [[0, 0, 0], [1, 1, 1]]}'):
        assert parse_waypoints(bad, 2) is None, bad


def test_waypoints_interpolate_per_hand_and_score_with_the_paper_metrics():
    way = np.array([[[0, 0, 0], [2, 0, 0]], [[0, 0, 0], [0, 0, 4]]], float)  # right moves in x, left in z
    traj = interpolate(way, 3)  # [3, 52, 3]
    np.testing.assert_allclose(traj[:, 0], [[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    np.testing.assert_allclose(traj[:, 51], [[0, 0, 0], [0, 0, 2], [0, 0, 4]])
    assert (traj[:, :26] == traj[:, :1]).all() and (traj[:, 26:] == traj[:, 26:27]).all()
    gt = traj.copy()
    gt[:, :26, 0] += 0.04  # right hand off by 4 cm, left exact
    m = score([way, None], [gt, gt], [None, None])
    assert m["samples"] == 2 and m["parsed"] == 1 and m["parse_rate"] == 0.5
    assert m["ade"] == pytest.approx(0.02) and m["fde"] == pytest.approx(0.02) and m["acc"] == 1.0
    assert np.isnan(score([None], [gt], [None])["ade"])


def test_prompt_baseline_runs_end_to_end_on_tiny_models(tmp_path, cache_cli):
    root = tmp_path / "egodex"
    for k, (task, n) in enumerate([("fold", 0), ("pour", 0), ("stack", 0)]):
        egodex_episode(root, "part1", task, n, 40, k)
    pipe = small_pipeline(tmp_path, "egodex", {"past_frames = 32": "past_frames = 8", "future_frames = 32": "future_frames = 8",
                                               "vlm_frames = 32": "vlm_frames = 4", "max_enc_tokens = 1536": "max_enc_tokens = 512"})
    assert cache_cli("manifest", "--dataset", pipe, "--root", root)[0] == 0
    out = tmp_path / "prompt.json"
    code, text, err = cache_cli("prompt-baseline", "--dataset", pipe, "--root", root, "--split", "all", "--models", "tiny",
                                "--max-new-tokens", "12", "--out", out, "--no-progress")
    assert code == 0, err
    res = json.loads(out.read_text())
    assert res["samples"] == 3 and len(res["answers"]) == 3 and res["target"] == "trajectory_camera"
    assert res["parsed"] == sum(a["parsed"] for a in res["answers"])
    assert all(a["answer"] for a in res["answers"])  # the tiny VLM's real generations, kept for inspection
    assert "parse_rate" in text and f"samples {res['samples']}" in text
    code, _, err = cache_cli("prompt-baseline", "--dataset", "physion-sim", "--limit", "1")
    assert code == 2 and "hand trajectories" in err
