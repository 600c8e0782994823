"""Shared helpers for the MAVLink tests: a trajectory and a fake autopilot process on loopback."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from nbx_edge.mavlink.sim_autopilot import sample_trajectory


def write_trajectory(path: Path, duration_s: float = 30.0) -> dict:
    t = np.linspace(0.0, duration_s, int(duration_s * 20) + 1)
    p = np.stack([0.5 * t, np.sin(t), -1.5 - 0.1 * np.cos(t)], 1)
    yaw = 0.2 * t
    q = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], 1)
    traj = {"t_s": t, "p_ned": p, "q": q}
    np.savez(path, **traj)
    return traj


@contextlib.contextmanager
def fake_autopilot(tmp_path: Path, style: str = "px4", link_config=None, lead_s: float = 0.5, extra=()):
    """(link, t0, record_path, traj): a MavlinkLink on an ephemeral 127.0.0.1 port and the
    simulated autopilot process streaming to it; flight time 0 is t0 (our clock)."""
    from nbx_edge.mavlink.link import MavlinkLink

    traj = write_trajectory(tmp_path / "traj.npz")
    link = MavlinkLink("udpin:127.0.0.1:0", link_config)
    port = link.link.port.getsockname()[1]
    record = tmp_path / f"record-{style}.json"
    t0 = time.monotonic() + lead_s
    proc = subprocess.Popen([sys.executable, "-m", "nbx_edge.mavlink.sim_autopilot", "--connect", f"udpout:127.0.0.1:{port}",
                             "--trajectory", str(tmp_path / "traj.npz"), "--style", style, "--t0", repr(t0),
                             "--record", str(record), "--duration", "60", *extra])
    try:
        yield link, t0, record, traj
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        link.stop()


def poll_until(link, predicate, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        link.poll(0.05)
        if predicate():
            return True
    return False


def read_record(path: Path) -> dict:
    return json.loads(path.read_text())


def expected_pose(traj: dict, t0: float, t_local: float):
    return sample_trajectory(traj, t_local - t0)
