"""`nbx-edge demo --frames 30`: simulated autopilot + depth FIFO through the real run path."""

from __future__ import annotations

import json
import subprocess
import sys

from nbx_edge import Edge

CLI = "from nbx_edge.cli import app; app()"


def test_demo_end_to_end(tmp_path, random_models_dir):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-c", CLI, "demo", "--frames", "30", "--out", str(out), "--models",
                        str(random_models_dir), "--time-limit", "40", "--quiet"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert "false_free" in r.stdout  # the summary table
    for name in ("map.nbx", "mesh.ply", "topdown.png", "summary.json"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "topdown.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    s = json.loads((out / "summary.json").read_text())
    assert s["frames_rendered"] == 30
    assert 1 <= s["frames"] <= 30 and s["frames"] == s["run"]["frames"]
    assert s["wall_s"] < 80.0  # 40 s of mapping (a loaded CI machine maps fewer frames) + setup and checks
    assert s["voxels_encoded"] > 0 and s["voxels_allocated"] >= s["voxels_encoded"]
    assert s["frame_rate_hz"] > 0 and s["obstacle_distance_rate_hz"] > 0
    f = s["is_free"]
    assert f["segments"] == 400 and 0 < f["ground_truth_free"] < 400
    assert f["false_free"] + f["correct_free"] == f["answered_free"]
    assert isinstance(s["false_free"], int) and isinstance(s["false_blocked"], int)
    # The run path's camera poses (ODOMETRY -> TIMESYNC -> interpolation -> mount) match the truth.
    assert s["camera_pose_error"]["frames"] == s["frames"]
    # Good to half the best TIMESYNC round trip at the flight's speed (<= 1 m/s), plus interpolation.
    half_rtt_s = s["run"]["mavlink"]["timesync_rtt_ms"] / 2e3
    assert s["camera_pose_error"]["max_translation_m"] < 0.005 + 1.0 * half_rtt_s
    assert s["camera_pose_error"]["max_rotation_deg"] < 0.2 + 60.0 * half_rtt_s  # yaw rate <= 45 deg/s
    ap = s["autopilot"]
    assert ap["all_mavlink2"] and ap["heartbeat_seen"]["component"] == 196
    assert ap["obstacle_distance"] > 0 and ap["message_interval_requests"] >= 1
    assert ap["last_obstacle_distance"]["frame"] == 12  # MAV_FRAME_BODY_FRD
    m = s["run"]["mavlink"]
    assert m["vehicle"]["autopilot"] == "px4" and m["pose_messages"]["ODOMETRY"] > 0 and m["timesync_round_trips"] > 0
    edge = Edge.load(out / "map.nbx", models=str(random_models_dir))
    assert edge.stats()["frames"] == s["frames"]
