"""The CLI contract: one run config (flags, --config files, a run's config.json fed back), one-line
errors with exit 2 for bad input, and docs that name every option of every command."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from conftest import run_main
from thinkjepa_train.data.synthetic import write_synthetic_store

pytestmark = [pytest.mark.integration, pytest.mark.lowest]  # version-sensitive APIs: CI runs these on the oldest versions too

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--dim", "32", "--depth", "2", "--heads", "2", "--epochs", "2", "--no-progress"]


@pytest.fixture
def train_cli(capsys):
    from thinkjepa_train.cli import main

    return lambda *args: run_main(main, list(args), capsys)


def test_a_runs_config_json_fed_back_reproduces_the_run(syn, tmp_path, train_cli):
    x, y = tmp_path / "x", tmp_path / "y"
    code, _, err = train_cli("fit", "--store", syn, "--lr", "3e-4", "--guidance-init", "tanh-gate", "--sources", "enc",
                             "--warmup-steps", "3", "--out", x, *SMALL)
    assert code == 0, err
    code, _, err = train_cli("fit", "--config", x / "config.json", "--out", y, "--no-progress")
    assert code == 0, err
    cx, cy = (json.loads((r / "config.json").read_text())["config"] for r in (x, y))
    assert cx == cy and cx["lr"] == 3e-4 and cx["sources"] == ["enc"] and cx["warmup_steps"] == 3
    a, b = load_file(x / "last.safetensors"), load_file(y / "last.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a if k.startswith("model."))


def test_toml_config_and_flags_override_it(syn, tmp_path, train_cli):
    cfg = tmp_path / "run.toml"
    cfg.write_text(f'store = "{syn}"\nconditioning = "adaln"\nlr = 2e-4\nepochs = 1\ndim = 32\ndepth = 2\nheads = 2\n')
    code, _, err = train_cli("fit", "--config", cfg, "--lr", "5e-4", "--out", tmp_path / "r", "--no-progress")
    assert code == 0, err
    saved = json.loads((tmp_path / "r" / "config.json").read_text())["config"]
    assert saved["conditioning"] == "adaln" and saved["lr"] == 5e-4 and saved["epochs"] == 1


BAD_INPUTS = [  # argv -> exit code, fragment of the one-line error
    (["fit", "--lr", "-1"], 2, "--lr"),
    (["fit", "--dim", "30", "--heads", "4"], 2, "heads of even width"),
    (["fit", "--model", "vlm-only", "--conditioning", "none"], 2, "--conditioning film"),
    (["fit", "--conditioning", "sideways"], 2, "--conditioning must be"),
    (["fit", "--sources", "enc,vision"], 2, "vision (alone)"),
    (["fit", "--guidance-init", "ones"], 2, "--guidance-init"),
    (["fit", "--select", "worst"], 2, "--select"),
    (["fit", "--attention", "sideways"], 2, "--attention"),
    (["fit", "--traj-frame", "pixels"], 2, "--traj-frame"),
    (["fit", "--enc-tokens", "-3"], 2, "--enc-tokens"),
    (["fit", "--layers", "3"], 2, "not in the store"),
    (["fit", "--sources", "vision"], 2, "vlm.keep_vision"),
    (["fit", "--task", "trajectory", "--store", "{world_only}"], 2, "--traj-frame world"),
    (["fit", "--config", "{bad_key}"], 2, "unknown key 'learning_rate'"),
    (["fit", "--config", "{bad_type}"], 2, "'lr' must be float"),
    (["fit", "--config", "{missing}"], 2, "--config file not found"),
    (["eval", "--run", "{nothing}"], 2, "no checkpoint"),
    (["fit", "--store", "{nothing}"], 2, "not a thinkjepa store"),
]


@pytest.mark.parametrize("argv,code,fragment", BAD_INPUTS, ids=[" ".join(a[:3]) for a, _, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(syn, tmp_path, train_cli, argv, code, fragment):
    (tmp_path / "bad_key.toml").write_text("learning_rate = 1e-3\n")
    (tmp_path / "bad_type.toml").write_text('lr = "fast"\n')
    world_only = tmp_path / "world.zarr"
    if "{world_only}" in argv:  # a store from before camera-frame targets
        write_synthetic_store(world_only, task="trajectory", world_only=True)
    names = {"bad_key": tmp_path / "bad_key.toml", "bad_type": tmp_path / "bad_type.toml",
             "missing": tmp_path / "missing.toml", "nothing": tmp_path / "nothing", "world_only": world_only}
    args = [a.format(**names) for a in argv]
    if args[0] == "fit" and "--store" not in args:
        args += ["--store", str(syn)]
    if args[0] == "fit":
        args += ["--out", str(tmp_path / "r"), "--no-progress"]
    got, out, err = train_cli(*args)
    assert got == code, (args, out, err)
    assert fragment in err and len(err.strip().splitlines()) == 1 and err.startswith("error: "), err


def _options(app) -> dict[str, list[str]]:
    """Every command's long options, from the typer app itself (sub-commands as 'grid run')."""
    import typer.main

    def walk(group, prefix=""):
        out = {}
        for name, cmd in group.commands.items():
            if hasattr(cmd, "commands"):  # a group, from whichever click the installed typer carries
                out.update(walk(cmd, f"{prefix}{name} "))
            else:  # --no-x twins implied
                out[f"{prefix}{name}"] = sorted(o for p in cmd.params for o in p.opts if o.startswith("--"))
        return out

    return walk(typer.main.get_command(app))


def test_docs_name_every_option_of_every_command():
    from thinkjepa_cache.cli import app as cache_app
    from thinkjepa_train.cli import app as train_app

    docs = {"thinkjepa-cache": (REPO / "docs" / "cli.md").read_text(),
            "thinkjepa-train": (REPO / "docs" / "train.md").read_text()}
    missing = []
    for tool, app in (("thinkjepa-cache", cache_app), ("thinkjepa-train", train_app)):
        for cmd, opts in _options(app).items():
            if f"`{cmd}" not in docs[tool]:
                missing.append(f"{tool} {cmd}")
            missing += [f"{tool} {cmd} {o}" for o in opts if o not in ("--help",) and not re.search(re.escape(o) + r"\b", docs[tool])]
    assert not missing, missing


def test_info_table_columns_line_up_whatever_the_dtype_names(syn, capsys):
    from thinkjepa_cache.cli import main

    code, out, _ = run_main(main, ["info", syn], capsys)
    assert code == 0 and "tables/samples.parquet" in out
    table = out.split("arrays:\n")[1].splitlines()
    table = [line for line in table if not line.startswith(("failed", "tables"))]
    assert any(" bool " in line for line in table) and any("uint16 (bfloat16)" in line for line in table)
    assert len({line.index(" MB") for line in table}) == 1  # one column for sizes, whatever the dtype's name


def test_missing_paper_models_stop_before_any_work_with_how_to_get_them(tmp_path, monkeypatch, capsys):
    """An offline node without the weights: one line naming the model, the cache looked in and the ways
    to get it, and nothing simulated or read first."""
    from huggingface_hub import constants

    from thinkjepa_cache.cli import main

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    data = tmp_path / "nodata"
    code, _, err = run_main(main, ["build", "--dataset", "physion-sim", "--root", data, "--models", "paper",
                                   "--store", tmp_path / "s.zarr"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    for fragment in ("facebook/vjepa2-vitl-fpc64-256", "empty-cache", "HF_HUB_OFFLINE", "--models DIR", "--vjepa"):
        assert fragment in err, fragment
    assert not data.exists() and not (tmp_path / "s.zarr").exists()  # nothing simulated, no store begun
    code, _, err = run_main(main, ["build", "--dataset", "physion-sim", "--vjepa", str(tmp_path), "--models", "tiny"], capsys)
    assert code == 2 and "no config.json" in err


def test_a_tokenizer_without_a_video_chat_template_is_a_user_error(tmp_path, pipe):
    """A bad checkpoint is the user's to fix: one line at model load, not a per-sample failure."""
    import shutil

    from thinkjepa_cache.encoders.qwen import QwenThinker
    from thinkjepa_cache.encoders.resolve import resolve_models
    from thinkjepa_cache.infra.errors import UserError

    folder = tmp_path / "vlm"
    shutil.copytree(resolve_models(pipe, "tiny").vlm, folder)
    cfg = json.loads((folder / "tokenizer_config.json").read_text())
    cfg["chat_template"] = "{% for m in messages %}{{ m['role'] }}{% endfor %}"
    (folder / "tokenizer_config.json").write_text(json.dumps(cfg))
    for extra in folder.glob("chat_template.*"):
        extra.unlink()
    with pytest.raises(UserError, match="video placeholder"):
        QwenThinker(str(folder), pipe.vlm, torch.device("cpu"), torch.float32)


CACHE_BAD_INPUTS = [  # stage one: argv -> exit code, fragment; none of them may simulate or write anything
    (["build", "--dataset", "physion-sim", "--limit", "0"], 2, "--limit must be >= 1"),
    (["build", "--dataset", "physion-sim", "--workers", "0"], 2, "--workers must be >= 1"),
    (["build", "--dataset", "physion-sim", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], 2, "not both"),
    (["build", "--dataset", "nosuchdataset"], 2, "nosuchdataset"),
    (["build", "--dataset", "physion-sim", "--workers", "2", "--decode-workers", "1"], 2, "--decode-workers is for a single"),
    (["prompt-baseline", "--dataset", "egodex", "--waypoints", "0"], 2, "--waypoints"),
    (["prompt-baseline", "--dataset", "egodex", "--split", "holdout"], 2, "--split"),
]


@pytest.mark.parametrize("argv,code,fragment", CACHE_BAD_INPUTS, ids=[" ".join(a[:4]) for a, _, _ in CACHE_BAD_INPUTS])
def test_stage_one_bad_input_is_one_line_before_any_work(tmp_path, capsys, argv, code, fragment):
    from thinkjepa_cache.cli import main

    data = tmp_path / "data"
    got, out, err = run_main(main, [*argv, "--root", data, *(["--store", tmp_path / "s.zarr"] if argv[0] == "build" else [])],
                             capsys)
    assert got == code and fragment in err and len(err.strip().splitlines()) == 1, (argv, out, err)
    assert not data.exists() and not (tmp_path / "s.zarr").exists()  # nothing simulated, no store begun
