"""``nbx-edge poses``: print the pose stream nbx-edge decodes from a link or a ``.tlog``.

One row per pose: stamp (s, our clock; a log's recorded clock on replay), position in the map
frame (m), quaternion (w, x, y, z) body -> map (FRD for NED, FLU for ENU), source message.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from nbx_edge.frames import R_ENU_NED, R_FLU_FRD, rotation_to_quat, quat_to_rotation

COLUMNS = ("stamp_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "source")


def to_map_frame(position_ned, q_ned_frd, map_frame: str):
    """(position [3], quaternion [4]) in the map frame ("ned": FRD->NED, "enu": FLU->ENU)."""
    if map_frame == "ned":
        return np.asarray(position_ned, float), np.asarray(q_ned_frd, float)
    R = R_ENU_NED @ quat_to_rotation(q_ned_frd) @ R_FLU_FRD
    return R_ENU_NED @ np.asarray(position_ned, float), rotation_to_quat(R)


def print_poses(conn: str, count: int = 0, csv: bool = False, map_frame: str = "ned", timeout_s: float = 10.0,
                out=None) -> int:
    """Print poses until ``count`` (0 = no limit), the end of a log, or ``timeout_s`` without one
    (live). Returns the process exit code: 0 if any pose was printed, 1 otherwise."""
    from nbx_edge.mavlink.link import MavlinkConfig, MavlinkLink

    out = out or sys.stdout
    link = MavlinkLink(conn, MavlinkConfig())
    rows = 0
    sep = "," if csv else "  "

    def emit(ev):
        nonlocal rows
        if count and rows >= count:
            return
        p, q = to_map_frame(ev.position_ned, ev.quaternion, map_frame)
        vals = [f"{ev.stamp_s:.6f}", *(f"{v:.4f}" for v in p), *(f"{v:.6f}" for v in q), ev.source]
        if not csv:
            vals = [f"{v:>12}" for v in vals[:-1]] + [vals[-1]]
        print(sep.join(vals), file=out, flush=True)
        rows += 1

    print(sep.join(COLUMNS if csv else [f"{c:>12}" for c in COLUMNS[:-1]] + [COLUMNS[-1]]), file=out, flush=True)
    link.on_pose = emit
    last = time.monotonic()
    try:
        while not (count and rows >= count):
            before = rows
            link.poll(0.1)
            if link.ended:
                break
            if rows > before:
                last = time.monotonic()
            elif time.monotonic() - last > timeout_s and not link.replay:
                break
    except KeyboardInterrupt:
        pass
    finally:
        link.stop()
    if rows == 0:
        d = link.decoder
        heard = ", ".join(f"{k} x{v}" for k, v in sorted(d.received.items())) or "no pose messages"
        why = "end of log" if link.replay else f"{timeout_s:.0f} s"
        vehicle = f"vehicle {d.vehicle.system_id}/{d.vehicle.component_id} ({d.vehicle.autopilot})" if d.vehicle else "no autopilot heartbeat"
        rejected = f"; rejected: {dict(d.rejected)}" if d.rejected else ""
        print(f"error: no poses decoded from {conn} ({why}); {vehicle}; heard: {heard}{rejected}. "
              "PX4 needs ODOMETRY, ArduPilot LOCAL_POSITION_NED + ATTITUDE_QUATERNION (EKF origin set).",
              file=sys.stderr)
        return 1
    return 0
