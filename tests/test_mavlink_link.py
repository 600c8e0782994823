"""MAVLink link against a fake autopilot process (pymavlink on both ends, loopback UDP)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from nbx_edge.mavlink import pose_buffer as pb
from nbx_edge.mavlink.connection import expand_connection, mavlink
from nbx_edge.mavlink.link import MavlinkConfig

from mavlink_helpers import expected_pose, fake_autopilot, poll_until, read_record


def test_expand_connection():
    assert expand_connection("udp:14550") == "udpin:0.0.0.0:14550"
    assert expand_connection(" tcp:127.0.0.1:5760 ") == "tcp:127.0.0.1:5760"
    assert expand_connection("/dev/ttyACM0,921600") == "/dev/ttyACM0,921600"
    with pytest.raises(ValueError, match="empty"):
        expand_connection("")
    with pytest.raises(ValueError, match="out of range"):
        expand_connection("udp:70000")
    with pytest.raises(ValueError, match="does not exist"):
        expand_connection("/nonexistent/flight.tlog")
    assert mavlink().WIRE_PROTOCOL_VERSION == "2.0"


def _check_pose_matches(link, traj, t0, tol_m=0.01):
    # The clock mapping is good to half the best TIMESYNC round trip; the vehicle moves <= 1.2 m/s.
    tol_m += 1.2 * (link.timesync.rtt_s or 0.0) / 2
    t = link.latest_pose_stamp - 0.1
    q = link.pose_at(t)
    assert q.ok, q.reason
    p_exp, q_exp = expected_pose(traj, t0, t)
    assert np.linalg.norm(q.position_ned - p_exp) < tol_m
    assert abs(abs(np.dot(q.quaternion, q_exp)) - 1.0) < 1e-4


@pytest.mark.parametrize("style,messages", [("px4", {"ODOMETRY"}), ("ardupilot", {"LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"})])
def test_streams_requested_decoded_and_time_synced(tmp_path, style, messages):
    with fake_autopilot(tmp_path, style) as (link, t0, record, traj):
        assert poll_until(link, lambda: len(link.buffer) > 30 and link.timesync.synced, 10.0)
        v = link.decoder.vehicle
        assert v.autopilot == style and v.system_id == 1
        assert set(link.decoder.received) == messages  # only what this autopilot was asked for
        assert link.stats.acks[0] >= len(messages)  # MAV_RESULT_ACCEPTED
        # Autopilot boot clock is 7.25 s ahead of the flight clock: TIMESYNC must have found it,
        # to within half the best round trip (the bound of the method).
        assert abs(link.timesync.offset_s - (7.25 - t0)) <= link.timesync.rtt_s / 2 + 1e-3
        _check_pose_matches(link, traj, t0)
        # Never extrapolate: after the newest sample there is no pose.
        assert link.pose_at(link.latest_pose_stamp + 0.05).reason == pb.NOT_YET
        poll_until(link, lambda: False, 1.2)  # let a heartbeat and the record file happen
        rec = read_record(record)
    hb = rec["heartbeat"]
    ml = mavlink()
    assert (hb["type"], hb["autopilot"], hb["component"], hb["system"]) == (
        ml.MAV_TYPE_ONBOARD_CONTROLLER, ml.MAV_AUTOPILOT_INVALID, ml.MAV_COMP_ID_OBSTACLE_AVOIDANCE, 1)
    assert rec["all_mavlink2"]
    assert rec["timesync_answered"] >= 1
    ids = {r["id"] for r in rec["requests"]}
    assert ids == {331} if style == "px4" else ids == {31, 32}


def test_rerequests_streams_that_stop(tmp_path):
    cfg = MavlinkConfig(stream_timeout_s=0.5, request_period_s=0.5)
    with fake_autopilot(tmp_path, "px4", cfg, extra=("--drop-streams-at", "1.0")) as (link, t0, record, traj):
        assert poll_until(link, lambda: link.stats.requests["ODOMETRY"] >= 2, 10.0)
        n = link.decoder.received["ODOMETRY"]
        assert poll_until(link, lambda: link.decoder.received["ODOMETRY"] > n + 10, 5.0)
        _check_pose_matches(link, traj, t0)


FAULT_AT_S = 2.5  # flight time of a fault: late enough that a loaded machine has the streams going


def test_odometry_reset_counter_is_a_discontinuity(tmp_path):
    with fake_autopilot(tmp_path, "px4", extra=("--reset-at", str(FAULT_AT_S))) as (link, t0, record, traj):
        assert poll_until(link, lambda: link.decoder.discontinuities >= 1, 10.0 + FAULT_AT_S)
        assert poll_until(link, lambda: link.latest_pose_stamp > t0 + FAULT_AT_S + 0.5, 5.0)
        # A frame stamped at the reset has no pose: the brackets straddle it.
        ts = [t0 + FAULT_AT_S + k * 0.002 for k in range(-20, 21)]
        reasons = {link.pose_at(t).reason for t in ts}
        assert pb.DISCONTINUITY in reasons
        q = link.pose_at(t0 + FAULT_AT_S + 0.3)
        p_exp, _ = expected_pose(traj, t0, t0 + FAULT_AT_S + 0.3)
        tol = 0.01 + 1.2 * (link.timesync.rtt_s or 0.0) / 2
        assert q.ok and np.linalg.norm(q.position_ned - (p_exp + [5.0, 0, 0])) < tol  # the jumped estimate


def test_autopilot_reboot_resyncs_clock(tmp_path):
    with fake_autopilot(tmp_path, "ardupilot", extra=("--reboot-at", str(FAULT_AT_S))) as (link, t0, record, traj):
        assert poll_until(link, lambda: link.decoder.discontinuities >= 1, 10.0 + FAULT_AT_S)
        assert poll_until(link, lambda: link.latest_pose_stamp > t0 + FAULT_AT_S + 1.0 and link.timesync.synced, 5.0)
        # After the reboot the boot clock restarted at 0: offset = -(reboot time on our clock).
        assert abs(link.timesync.offset_s + (t0 + FAULT_AT_S)) <= link.timesync.rtt_s / 2 + 1e-3
        _check_pose_matches(link, traj, t0)


def test_sim_autopilot_sends_late_pre_reboot_messages_on_the_first_boot_clock(tmp_path):
    """A message due before --reboot-at but sent after the fault was applied (the process was
    descheduled and catches up) is stamped on the first boot clock; it used to be stamped on the new
    one, a negative time that made pymavlink raise and killed the simulated autopilot (a flaky
    test_autopilot_reboot_resyncs_clock)."""
    import argparse

    from nbx_edge.mavlink.connection import mavutil
    from nbx_edge.mavlink.sim_autopilot import SimAutopilot
    from mavlink_helpers import write_trajectory

    write_trajectory(tmp_path / "traj.npz")
    rx = mavutil().mavlink_connection("udpin:127.0.0.1:0", dialect="common")
    port = rx.port.getsockname()[1]
    t0, reboot_at, boot_offset = time.monotonic(), 2.5, 7.25
    args = argparse.Namespace(connect=f"udpout:127.0.0.1:{port}", trajectory=str(tmp_path / "traj.npz"),
                              style="ardupilot", system_id=1, t0=t0, t0_file=None, boot_offset_s=boot_offset,
                              stream_rate_hz=0.0, duration=1.0, record=None, drop_streams_at=None,
                              reset_at=None, reboot_at=reboot_at)
    sim = SimAutopilot(args)
    try:
        sim.faults(t0 + reboot_at + 0.2)                   # the reboot is applied ...
        sim.send_stream(32, t0 + reboot_at - 0.1)          # ... then a message due before it goes out
        sim.send_stream(32, t0 + reboot_at + 0.1)
        stamps = []
        end = time.monotonic() + 5.0
        while len(stamps) < 2 and time.monotonic() < end:
            msg = rx.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.5)
            if msg is not None:
                stamps.append(msg.time_boot_ms)
    finally:
        sim.link.close()
        rx.close()
    assert len(stamps) == 2                                 # int() truncates: within 1 ms
    assert abs(stamps[0] - (boot_offset + reboot_at - 0.1) * 1e3) <= 1 and abs(stamps[1] - 100) <= 1


def test_obstacle_distance_reaches_the_autopilot(tmp_path):
    from nbx_edge.frames import quat_to_rotation
    from nbx_edge.mavlink.obstacle import UINT16_MAX, ObstacleConfig, ObstaclePublisher

    def world(points_ned):
        # A wall at north >= 6 m; unknown space east of 2.5 m; the rest known free.
        return points_ned[:, 0] >= 6.0, points_ned[:, 1] > 2.5

    with fake_autopilot(tmp_path, "px4") as (link, t0, record, traj):
        assert poll_until(link, lambda: len(link.buffer) > 10, 10.0)
        link.start()
        pub = ObstaclePublisher(link, world, ObstacleConfig(max_distance_m=8.0)).start()
        time.sleep(2.5)
        pub.stop()
        time.sleep(1.2)  # the record file is rewritten every second
        rec = read_record(record)
        offset = link.timesync.offset_s
    # The autopilot is gone: with no fresh pose nothing is sent (the autopilot times the data out).
    time.sleep(0.6)
    assert not pub.publish_once() and pub.skipped_stale >= 1
    od = rec["last_obstacle_distance"]
    ml = mavlink()
    assert od["frame"] == ml.MAV_FRAME_BODY_FRD and od["increment"] == 0 and od["increment_f"] == 5.0
    assert od["min_distance"] == 20 and od["max_distance"] == 800 and len(od["distances"]) == 72
    assert od["component"] == ml.MAV_COMP_ID_OBSTACLE_AVOIDANCE and od["angle_offset"] == 0.0
    d = np.array(od["distances"])
    # Where the vehicle was when it was sent (autopilot clock -> ours), and its heading.
    p, q = expected_pose(traj, t0, od["time_usec"] * 1e-6 - offset)
    R = quat_to_rotation(q)
    yaw = np.arctan2(R[1, 0], R[0, 0])
    bearing = np.deg2rad(5.0 * np.arange(72)) + yaw  # sector directions in NED
    north = int(np.argmin(np.abs(np.angle(np.exp(1j * bearing)))))
    assert abs(d[north] / 100 - (6.0 - p[0]) / np.cos(bearing[north])) < 0.15
    assert d.min() == d[north] or abs(int(d.min()) - int(d[north])) <= 10
    south = int(np.argmin(np.abs(np.angle(np.exp(1j * (bearing - np.pi))))))
    east = int(np.argmin(np.abs(np.angle(np.exp(1j * (bearing - np.pi / 2))))))
    assert d[south] == 801  # known free to max range: max_distance + 1
    assert d[east] == UINT16_MAX  # runs into unknown space before any obstacle
    span = rec["obstacle_distance_last_s"] - rec["obstacle_distance_first_s"]
    rate = (rec["obstacle_distance"] - 1) / span
    assert rec["obstacle_distance"] >= 10 and rate > 5.0, rate  # target 10 Hz; lenient on a loaded machine
