"""The probe of what carries motion (benchmarks/encoder_motion.py), run as a user runs it: on push-policy
pusher episodes through the tiny V-JEPA, the latent change is predictable from the true state change
with the smooth patch filters the tiny models ship, better than with i.i.d. ones, and worse with the
states shuffled (docs/planning.md, "Smooth patch filters")."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import REPO

pytestmark = pytest.mark.slow


def test_smooth_patch_filters_make_the_latent_change_predictable_from_the_state():
    out = subprocess.run([sys.executable, str(REPO / "benchmarks" / "encoder_motion.py"), "--episodes", "100",
                          "--epochs", "30"], capture_output=True, text=True, timeout=1800, check=True).stdout
    rows = {}
    for line in out.splitlines()[1:]:
        model, name, _, _, ratio, shuffled, _, _ = line.split()
        rows[model, name] = float(ratio), float(shuffled)
    smooth, raw = rows["64/16/4", "state"], rows["64/16/0", "state"]
    assert smooth[0] < 0.9 and smooth[1] > 1.1, out  # below persistence; shuffling the states costs
    assert smooth[0] < raw[0], out
