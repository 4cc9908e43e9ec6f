"""One validator for the three kinds of TOML file (pipeline, `fit --config`, grid): the same mistake is
the same one line, naming the file and the dotted key, from the real commands."""

from __future__ import annotations

import pytest

from conftest import run_main

pytestmark = pytest.mark.unit

PIPELINE = "[dataset]\nname = 'x'\n[sampling]\n{line}\n"
CONFIG = "{line}\n"
GRID = "[grid]\nmetrics = ['acc']\n[base]\nepochs = 1\n[rows.a]\n{line}\n"
FILES = {"pipeline": (PIPELINE, "sampling."), "config": (CONFIG, ""), "grid": (GRID, "rows.a.")}


def run(kind: str, path, tmp_path, capsys) -> tuple[int, str]:
    from thinkjepa_cache.cli import main as cache_main
    from thinkjepa_train.cli import main as train_main

    if kind == "pipeline":
        code, _, err = run_main(cache_main, ["manifest", "--dataset", path, "--root", tmp_path], capsys)
    elif kind == "config":
        code, _, err = run_main(train_main, ["fit", "--config", path, "--store", tmp_path / "none.zarr"], capsys)
    else:
        code, _, err = run_main(train_main, ["grid", "run", path, "--store", tmp_path / "none.zarr", "--out", tmp_path / "g"],
                                capsys)
    return code, err.strip()


@pytest.mark.parametrize("kind", FILES)
@pytest.mark.parametrize("key, value, says", [
    ("colour", "'red'", "unknown key '{p}colour' (known: "),
    ("{int_key}", "'eight'", "'{p}{int_key}' must be int, got 'eight'"),
    ("{int_key}", "true", "'{p}{int_key}' must be int, got True"),  # a bool is not a number
    ("{list_key}", "[0, 'a']", "'{p}{list_key}' must be a list of {item}s, got "),
])
def test_the_same_mistake_is_the_same_line_in_every_kind_of_file(kind, key, value, says, tmp_path, capsys):
    template, prefix = FILES[kind]
    int_key = "past_frames" if kind == "pipeline" else "epochs"
    list_key, item = ("layers", "int") if kind == "pipeline" else ("sources", "str")
    section = "vlm" if "list" in key and kind == "pipeline" else "sampling"
    key = key.format(int_key=int_key, list_key=list_key)
    path = tmp_path / f"{kind}.toml"
    path.write_text(template.replace("[sampling]", f"[{section}]").format(line=f"{key} = {value}"))
    code, err = run(kind, path, tmp_path, capsys)
    p = prefix.replace("sampling.", f"{section}.")
    expected = says.format(p=p, int_key=int_key, list_key=list_key, item=item)
    assert code == 2 and err.startswith(f"error: {path}: ") and expected in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize("kind", FILES)
def test_unparsable_and_unknown_sections_read_alike(kind, tmp_path, capsys):
    path = tmp_path / f"{kind}.toml"
    path.write_text("[broken\n")
    code, err = run(kind, path, tmp_path, capsys)
    assert code == 2 and f"{path}: not valid TOML (" in err and len(err.splitlines()) == 1, err
    if kind == "config":  # a run config has no sections: a table is a value of the wrong type or an unknown key
        return
    path.write_text((FILES[kind][0].format(line="") + "\n[extras]\na = 1\n"))
    code, err = run(kind, path, tmp_path, capsys)
    assert code == 2 and f"{path}: unknown section [extras] (known: [" in err, err
