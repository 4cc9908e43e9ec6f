"""Ctrl-C is "Aborted!" and exit 1 from both CLIs' one error boundary (docs/cli.md), never a silent 130."""

from __future__ import annotations

import pytest
import typer

from thinkjepa_cache.errors import run_cli

pytestmark = pytest.mark.unit


def test_an_interrupt_is_aborted_and_exit_1(capsys, monkeypatch):
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

    @app.command()
    def work(n: int = 1):
        raise KeyboardInterrupt

    @app.command()
    def other():
        pass

    monkeypatch.setattr("sys.argv", ["thinkjepa-cache", "work"])
    with pytest.raises(SystemExit) as e:
        run_cli(app)
    assert e.value.code == 1 and "Aborted!" in capsys.readouterr().err
