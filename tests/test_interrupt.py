"""The error boundary of both CLIs (docs/cli.md): Ctrl-C is "Aborted!" and exit 1, never a silent 130; a failed
allocation is the out-of-memory line, never an "unexpected" one."""

from __future__ import annotations

import pytest
import typer

from thinkjepa_cache.infra.errors import run_cli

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


def test_a_failed_allocation_is_the_out_of_memory_line_whichever_library_raised_it():
    from thinkjepa_cache.infra.errors import describe

    torch_cpu = RuntimeError("[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: can't allocate memory: "
                             "you tried to allocate 91000000000 bytes. Error code 12 (Cannot allocate memory)")
    for e in (MemoryError(), torch_cpu, RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB")):
        code, line = describe(e)
        assert code == 1 and line.startswith("out of memory:") and "unexpected" not in line, line
