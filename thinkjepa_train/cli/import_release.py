"""`import-release`: a release checkpoint (ckpt_best.pt / ckpt_latest.pt) as a run folder that eval,
rollout, predict, tabulate and grids accept (docs/release.md)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Optional

import typer

from .app import app


def parse_set(items: list[str]) -> dict:
    """--set KEY=VALUE pairs; a value is read as a TOML value (480, true, "last", [...]) or else taken as text."""
    from thinkjepa_cache.infra.errors import UserError

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set {item!r}: expected KEY=VALUE with a run option's name (e.g. --set layers=all)")
        try:
            out[key.strip().replace("-", "_")] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip().replace("-", "_")] = value
    return out


@app.command("import-release")
def import_release(
    checkpoint: Path = typer.Argument(..., help="The release's ckpt_best.pt or ckpt_latest.pt."),
    out: Optional[Path] = typer.Option(None, help="Run folder to write (must not hold a run; not needed with --print-config)."),
    store: str = typer.Option(..., help="The store the run evaluates on (its layout: latent, patch and VLM sizes)."),
    profile: str = typer.Option(..., help="release-v1 | release-v2: the trainer version that wrote the checkpoint "
                                          "(their keys are the same)."),
    heads: int = typer.Option(6, help="Predictor heads (not in the weight shapes; the release uses 6)."),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="KEY=VALUE: a run option over what the profile and "
                                                                  "the checkpoint's args give (repeatable)."),
    ignore_arg: Optional[list[str]] = typer.Option(None, help="A checkpoint arg this importer does not know, to leave "
                                                              "out once you know it changes nothing (repeatable)."),
    without_args: bool = typer.Option(False, "--without-args", help="Import a checkpoint that holds no training "
                                      "args with the profile's options as they are (nothing to check them against)."),
    print_config: bool = typer.Option(False, help="Print the run config the import would write, and write nothing."),
) -> None:
    """Map the release's `predictor` and `cls_model` weights to ours; sizes from the weight shapes, every
    option the checkpoint's own training args determine from them (docs/release.md)."""
    from thinkjepa_cache.infra.errors import UserError

    from ..release.checkpoint import import_checkpoint, import_config, mapped_state, read_release_checkpoint

    overrides, ignore = parse_set(set_ or []), set(ignore_arg or [])
    if print_config:
        doc = read_release_checkpoint(checkpoint)
        cfg = import_config(doc, mapped_state(doc)[0], profile, store, heads, overrides, ignore, without_args)
        typer.echo(json.dumps(cfg.to_dict(), indent=1))
        return
    if out is None:
        raise UserError("import-release needs --out RUN_DIR (or --print-config to only show the config)")
    import_checkpoint(checkpoint, out, profile, store, heads=heads, overrides=overrides, ignore_args=ignore, echo=typer.echo,
                      without_args=without_args)
