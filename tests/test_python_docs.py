"""docs/python.md's code blocks run, in order, in one namespace, in a folder with my_clips/."""

from __future__ import annotations

import pytest

import csv
import os
import re
from pathlib import Path

from datautil import video

pytestmark = pytest.mark.integration

DOC = Path(__file__).resolve().parents[1] / "docs" / "python.md"


def test_the_python_docs_run(tmp_path, tiny_models, capsys):
    clips = tmp_path / "my_clips"
    with open(tmp_path / "labels.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "label", "split"])
        for i in range(10):
            video(clips / f"c{i}.mp4", 40, i)
            w.writerow([f"c{i}.mp4", i % 2, "train" if i < 6 else ("val" if i < 8 else "test")])
    (tmp_path / "labels.csv").rename(clips / "labels.csv")
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) >= 5
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        namespace: dict = {}
        for i, code in enumerate(blocks):
            exec(compile(code, f"docs/python.md block {i + 1}", "exec"), namespace)
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    assert "10 samples, 0 failed" in out and "videos" in out
    assert "sample_id" in out and "prob" in out  # the predictions table's head
    assert namespace["metrics"]["samples"] == 2 and namespace["table"].shape[0] == 2
