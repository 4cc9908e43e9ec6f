"""Guidance carries what the VLM sees: the end-to-end cue test (guidance at init: test_guidance_init.py).

The cue test makes its own videos in the Physion layout (thinkjepa_cache.datasets.cue): a bright square
on the frames that only the VLM samples marks the positive trials. It builds them with the tiny models
through the real stage-one pipeline, then trains at the default settings, so the label reaches the
predictor only through the real VLM's hidden states and the guidance.
"""

from __future__ import annotations

import json

import pytest
import torch

from conftest import run_captured
from thinkjepa_train.config.settings import TrainConfig
from thinkjepa_train.training.evaluate import evaluate
from thinkjepa_train.training.fit import fit

from trainutil import QUIET, opened

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def cue_store(tmp_path_factory, pipe, tiny_models):
    """96 cue trials built with the tiny models (the label is visible only in VLM-only frames)."""
    from thinkjepa_cache.build.builder import run_build
    from thinkjepa_cache.datasets.cue import cue_frames, write_cue_dataset
    from conftest import sim_rows

    root = tmp_path_factory.mktemp("cue") / "data"
    write_cue_dataset(root, pipe.sampling, trials=96)
    marked = cue_frames(48, pipe.sampling)
    path = root.parent / "cue.zarr"
    res = run_build(pipe, sim_rows(root, pipe), root, path, tiny_models, decode_workers=0)
    assert res.committed == 96 and not res.failed
    from thinkjepa_cache.store import Store

    st = Store.open(path)
    past, vlm = st.read("frames/past", slice(None)), st.read("frames/vlm", slice(None))
    assert not set(marked) & set(past.ravel().tolist())  # the dense window never shows the cue
    assert set(marked) <= set(vlm[0].tolist())  # the VLM does
    return path


def cli(*args) -> tuple[int, str, str]:
    """thinkjepa-train in-process, its output captured (module-scoped fixtures cannot use capsys)."""
    from thinkjepa_train.cli import main

    return run_captured(main, args)


@pytest.fixture(scope="module")
def film_run(cue_store, tmp_path_factory):
    """The default run (`fit --store cue.zarr`, nothing else) and its test evaluation, through the CLI:
    shared by the cue test and the batch-mean test, which needs a per-sample run of the same settings."""
    run = tmp_path_factory.mktemp("cue-runs") / "film"
    fit_code, fit_out, fit_err = cli("fit", "--store", cue_store, "--out", run, "--no-progress")
    assert fit_code == 0, fit_err
    code, out, err = cli("eval", "--run", run, "--split", "test")
    assert code == 0, err
    return run, fit_out, out


def test_film_reads_a_cue_only_the_vlm_sees_at_the_default_settings(film_run, cue_store, tmp_path):
    """Default-length run: film is well above none on held-out samples, and permuting the VLM features
    across samples at eval removes the gain; diagnostics land in the run's files."""
    run, fit_out, eval_out = film_run
    assert "warning: the val split has 12 samples" in fit_out
    film = json.loads((run / "eval-test.json").read_text())
    gain = film["guidance_gain"]
    assert "guidance gain (auc" in eval_out and f"{gain['gain']:+.4f}" in eval_out
    evals = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if '"eval"' in x]
    assert len(evals) == 20 and all(len(r["guidance"]) == 4 for r in evals)  # every eval, every block
    assert {"gamma", "beta", "ratio"} <= set(evals[-1]["guidance"][0])
    assert evals[-1]["guidance"][-1]["ratio"] > 3 * evals[0]["guidance"][-1]["ratio"] > 0  # guidance opens
    assert (run / "guidance.png").is_file() and (run / "curves.png").is_file()
    none = default_run_accuracy(cue_store, tmp_path / "none", conditioning="none")
    assert film["acc"] >= none + 0.25, (film["acc"], none)
    assert gain["own"] > 0.9 and gain["permuted"] < 0.7 and gain["gain"] > 0.25, gain


def test_tanh_gate_is_one_flag_away_and_guidance_diagnostics_show_its_gate(cue_store, tmp_path):
    cfg = TrainConfig(store=str(cue_store), guidance_init="tanh-gate", epochs=2)
    metrics = fit(cfg, tmp_path / "tanh", **QUIET).metrics
    assert {"block", "gamma", "beta", "gate", "ratio"} == set(metrics["guidance"][0])
    assert 0 < metrics["guidance"][0]["gate"] < 0.01  # after 16 steps at lr 1e-4 the gate is still nearly shut


def test_v1s_batch_averaged_guidance_cannot_carry_a_per_sample_cue(film_run):
    """The release v1 bug the v1 profile reproduces (docs/release.md): with the VLM features averaged
    over the batch (guidance_batch_mean), every sample of a batch gets the same FiLM, so what the VLM saw
    of one sample cannot reach its own prediction. On the trained cue run's weights and a batch of the
    cue store's test split: permuting the VLM features within the batch leaves every output as it was
    (to float summation order) under the batch mean, and moves them under the per-sample default. What
    that costs a trained v1 model in accuracy on the cue: the slow test below."""
    import dataclasses

    from thinkjepa_train.data.samples import StoreData

    model, _, cfg = opened(film_run[0], None)
    moved = {}
    for batch_mean in (False, True):
        c = dataclasses.replace(cfg, guidance_batch_mean=batch_mean)
        ds = StoreData(c).dataset("test")
        batch = torch.utils.data.default_collate([ds[k] for k in range(8)])
        batch = {k: v.float() if v.is_floating_point() else v for k, v in batch.items()}
        perm = torch.roll(torch.arange(8), 1)  # every sample gets another's VLM features
        vlm = [k for k in batch if k.split("_")[0] in c.sources]
        assert vlm, sorted(batch)
        permuted = {k: v[perm] if k in vlm else v for k, v in batch.items()}
        model.cfg = c
        with torch.no_grad():
            a, b = model(batch), model(permuted)
        moved[batch_mean] = max(float((a[k] - b[k]).abs().max()) for k in a if torch.is_tensor(a[k]) and a[k].is_floating_point())
    assert moved[True] < 1e-5 and moved[False] > 1e-3, moved


@pytest.mark.slow
def test_v1s_batch_averaged_guidance_loses_the_cue_in_training(film_run, cue_store, tmp_path):
    """Trained with the batch mean at the default settings, the cue's accuracy is lost."""
    per_sample = json.loads((film_run[0] / "eval-test.json").read_text())["acc"]
    batch_mean = default_run_accuracy(cue_store, tmp_path / "batch-mean", guidance_batch_mean=True)
    assert per_sample >= batch_mean + 0.2, (per_sample, batch_mean)
    assert batch_mean <= 0.75, batch_mean


@pytest.mark.slow
def test_film_is_close_to_the_vlm_only_model(film_run, cue_store, tmp_path):
    """The guided predictor reads the cue about as well as the VLM-only model (V-JEPA input zeroed)."""
    film = json.loads((film_run[0] / "eval-test.json").read_text())["acc"]
    vlm_only = default_run_accuracy(cue_store, tmp_path / "vlm-only", model="vlm-only")
    assert film >= vlm_only - 0.1, (film, vlm_only)


def default_run_accuracy(store, out, **options) -> float:
    """Test-split accuracy of a default-length run with these options."""
    fit(TrainConfig(store=str(store), **options), out, **QUIET)
    model, data, c = opened(out, None)
    return evaluate(model, data, "test", torch.device("cpu"), c).metrics["acc"]
