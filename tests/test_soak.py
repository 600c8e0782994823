"""Soak (slow, not in make test): tools/soak.py with a memory bound keeps RSS flat."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bounded_soak_keeps_rss_flat(tmp_path):
    bound = 300
    r = subprocess.run([sys.executable, str(REPO / "tools" / "soak.py"), "--frames", "1500", "--out", str(tmp_path),
                        "--max-voxels", str(bound), "--lap-s", "10"], capture_output=True, text=True, timeout=6 * 3600)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["frames"] == 1500 and s["voxels_evicted_total"] > 0
    assert s["voxels_allocated_max"] <= bound
    assert abs(s["rss_slope_mib_per_1000_frames_second_half"]) < 20.0, s
