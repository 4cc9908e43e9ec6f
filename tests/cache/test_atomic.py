"""Final outputs are written by rename (issue 31): a writer that fails half-way leaves the old file as it
was and no temporary behind; the plots and tables go through it."""

from __future__ import annotations

import pytest

from thinkjepa_cache.infra.jsonio import atomic_path

pytestmark = pytest.mark.unit


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "table.png"
    out.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(out) as tmp:
            assert tmp.parent == out.parent and tmp.suffix == ".png"  # writers that infer a format from it
            tmp.write_bytes(b"half")
            raise RuntimeError("killed mid-write")
    assert out.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["table.png"]
    with atomic_path(out) as tmp:
        tmp.write_bytes(b"new")
    assert out.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["table.png"]


def test_a_matplotlib_figure_lands_whole(tmp_path):
    from thinkjepa_train.viz.plots import pyplot

    plt = pyplot()
    fig = plt.figure()
    with atomic_path(tmp_path / "f.png") as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and len(list(tmp_path.iterdir())) == 1
