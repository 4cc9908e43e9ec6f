"""Inputs checked where they enter (issue 31): labels that are not whole 0/1 classes are refused with
one line naming the row, never rounded into a class, and never an unexpected error."""

from __future__ import annotations

import pytest

from thinkjepa_cache.datasets.manifest import validate_rows
from thinkjepa_cache.datasets.videos import as_label
from thinkjepa_cache.infra.errors import UserError

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("value", ["0.9", "1.7", "inf", "-inf", "nan", "2", "-1", "yes"])
def test_a_labels_table_label_must_be_0_or_1(value):
    with pytest.raises(UserError, match=r"labels.csv row 3: label must be 0 or 1 \(or empty\), got"):
        as_label(value, "labels.csv row 3")


def test_whole_labels_and_empty_ones_pass():
    assert [as_label(v, "x") for v in ("0", "1", "1.0", "0.0", "", None)] == [0, 1, 1, 0, -1, -1]


@pytest.mark.parametrize("label", [0.9, 1.7, float("inf"), float("nan"), True])
def test_a_manifest_label_must_be_a_whole_number(label):
    rows = [{"sample_id": "a", "split": "train", "video": "a.mp4", "label": label}]
    with pytest.raises(UserError) as e:
        validate_rows(rows, "m.parquet", None)
    assert str(e.value).startswith("m.parquet: row") and "(a): bad label" in str(e.value), e.value
    assert len(str(e.value).splitlines()) == 1


def test_a_whole_manifest_label_passes():
    rows = [{"sample_id": "a", "split": "train", "video": "a.mp4", "label": 1.0}]
    assert validate_rows(rows, "m.parquet", None)[0]["label"] == 1
