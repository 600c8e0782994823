"""Soak script: tools/soak.py records as it goes (a killed run keeps its data), summarises and
plots; the long bounded soak itself is slow (marker ``slow``, not in make test)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SOAK = [sys.executable, str(REPO / "tools" / "soak.py")]
TINY = ["--scale", "16", "--lap-s", "1.0", "--threads", "1"]  # 40x30 frames, 10-frame laps


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_soak_records_summarises_and_plots(tmp_path):
    r = subprocess.run(SOAK + ["--frames", "12", "--max-voxels", "30", "--plot", "--out", str(tmp_path)] + TINY,
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s == json.loads((tmp_path / "summary.json").read_text())
    rows = _rows(tmp_path / "soak.csv")
    assert [int(x["frame"]) for x in rows] == list(range(12)) and s["frames"] == 12
    assert s["rss_mib_max"] == max(float(x["rss_mib"]) for x in rows) > 0
    assert s["latency_ms_p50_first10pct"] > 0 and s["latency_ms_p99_last10pct"] >= s["latency_ms_p50_last10pct"]
    assert s["voxels_allocated_max"] <= 30 and s["voxels_evicted_total"] > 0  # crossed into lap 2 (+20 m)
    assert s["hours_for_20000_frames"] == pytest.approx(s["seconds_per_frame"] * 20000 / 3600)
    assert all(float(x["encode_ms"]) + float(x["decode_ms"]) <= float(x["integrate_ms"]) + 1.0 for x in rows)
    assert (tmp_path / "soak.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_killed_soak_keeps_its_frames(tmp_path):
    """kill -9 mid-run: every finished frame is in the CSV; --summarize rebuilds summary and plot."""
    p = subprocess.Popen(SOAK + ["--frames", "100000", "--out", str(tmp_path)] + TINY,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=REPO)
    try:
        end = time.monotonic() + 300
        while time.monotonic() < end and p.poll() is None:
            if (tmp_path / "soak.csv").exists() and len(_rows(tmp_path / "soak.csv")) >= 6:
                break
            time.sleep(0.2)
        assert p.poll() is None, p.stderr.read().decode()[-3000:]
        os.kill(p.pid, signal.SIGKILL)
    finally:
        p.wait(30)
    assert not (tmp_path / "summary.json").exists()
    n = len(_rows(tmp_path / "soak.csv"))
    assert n >= 6
    r = subprocess.run(SOAK + ["--summarize", str(tmp_path), "--plot"], capture_output=True, text=True, timeout=120,
                       cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["frames"] == n and s["summarized_from_csv"] and s["rss_mib_last"] > 0
    assert (tmp_path / "soak.png").stat().st_size > 1000


@pytest.mark.slow
def test_bounded_soak_keeps_rss_flat(tmp_path):
    bound = 300
    # 2 ORT threads, the runtime's default: the crop lanes and the shared arena, as a user runs them
    r = subprocess.run(SOAK + ["--frames", "1500", "--out", str(tmp_path), "--max-voxels", str(bound), "--lap-s", "10",
                               "--threads", "2"], capture_output=True, text=True, timeout=6 * 3600)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["frames"] == 1500 and s["voxels_evicted_total"] > 0 and s["threads"] == 2
    assert s["voxels_allocated_max"] <= bound
    # a leak grows; RSS may fall once the map is at its bound (glibc returns freed heap: -27 MiB per 1000
    # frames in session 7's 2-thread run)
    assert s["rss_slope_mib_per_1000_frames_second_half"] < 20.0, s
