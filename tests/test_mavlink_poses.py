"""Pose buffer, decoding, time sync, OBSTACLE_DISTANCE sectors, tlog replay and `nbx-edge poses`."""

from __future__ import annotations

import math
import struct
import subprocess
import sys

import numpy as np
import pytest

from nbx_edge.frames import quat_slerp, quat_to_rotation
from nbx_edge.mavlink import pose_buffer as pb
from nbx_edge.mavlink.connection import mavlink
from nbx_edge.mavlink.decode import PoseDecoder, euler_to_quat
from nbx_edge.mavlink.obstacle import UINT16_MAX, ObstacleConfig, obstacle_distances, sector_distances_cm
from nbx_edge.mavlink.timesync import TimeSync

CLI = "from nbx_edge.cli import app; app()"


def yaw_q(yaw):
    return np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])


def test_buffer_interpolates_and_never_extrapolates():
    b = pb.PoseBuffer(history_s=10.0, max_gap_s=0.2)
    assert b.query(1.0).reason == pb.NO_POSE
    b.add_pose(1.0, [0, 0, 0], yaw_q(0.0))
    b.add_pose(1.1, [1, 2, -3], yaw_q(1.0))
    q = b.query(1.025)
    assert q.ok
    np.testing.assert_allclose(q.position_ned, [0.25, 0.5, -0.75], atol=1e-12)
    np.testing.assert_allclose(q.quaternion, quat_slerp(yaw_q(0), yaw_q(1.0), 0.25), atol=1e-12)
    np.testing.assert_allclose(q.T_ned_frd[:3, :3], quat_to_rotation(yaw_q(0.25)), atol=1e-12)
    assert b.query(1.1).ok and b.query(1.0).ok  # the ends themselves
    assert b.query(1.1000001).reason == pb.NOT_YET
    assert b.query(0.99).reason == pb.BEFORE_HISTORY
    b.add_pose(1.5, [0, 0, 0], yaw_q(0))  # 0.4 s gap > max_gap_s: stale
    assert b.query(1.3).reason == pb.GAP
    b.add_pose(1.6, [9, 9, 9], yaw_q(0), epoch=1)  # reset between 1.5 and 1.6
    assert b.query(1.55).reason == pb.DISCONTINUITY
    assert not b.add_pose(1.55, [0, 0, 0], yaw_q(0), epoch=1)  # out of order: ignored
    assert not b.add_position(2.0, [np.nan, 0, 0])


def test_buffer_separate_streams_and_pruning():
    b = pb.PoseBuffer(history_s=1.0, max_gap_s=0.5)
    for k in range(40):
        b.add_position(0.1 * k, [k, 0, 0])
    for k in range(40):
        b.add_attitude(0.1 * k + 0.05, yaw_q(0.01 * k))
    assert b.latest_stamp == pytest.approx(3.9)
    q = b.query(3.5)
    assert q.ok and q.position_ned[0] == pytest.approx(35.0)
    assert b.query(1.0).reason == pb.BEFORE_HISTORY  # pruned (history 1 s)


def test_timesync_round_trip_and_one_way_bound():
    ts = TimeSync()
    assert ts.offset_s is None
    ts.observe(remote_s=104.8, local_receive_s=1000.0)  # offset >= -895.2 (the link only adds latency)
    assert ts.offset_s == pytest.approx(-895.2)
    # Round trips: remote = local - 895.1; the smallest RTT sample wins.
    for rtt in (0.010, 0.002, 0.030):
        send = 2000.0
        recv = send + rtt
        tc1 = (send + rtt / 2 - 895.1) * 1e9
        assert ts.add_round_trip(int(tc1), int(send * 1e9), int(recv * 1e9))
    assert ts.synced and ts.rtt_s == pytest.approx(0.002)
    assert ts.offset_s == pytest.approx(-895.1, abs=1e-6)
    assert ts.to_local(ts.to_remote(5.0)) == pytest.approx(5.0)
    assert not ts.add_round_trip(0, int(10e9), int(5e9))  # negative round trip: rejected
    # After a reboot (reset, new one-way bound), a late answer stamped by the old clock is refused.
    ts.reset()
    ts.observe(remote_s=3.0, local_receive_s=2001.0)  # new boot clock: offset ~ -1998
    assert not ts.add_round_trip(int((2001.0 - 895.1) * 1e9), int(2001.0 * 1e9), int(2001.001 * 1e9))
    assert not ts.synced and ts.offset_s == pytest.approx(-1998.0)


def _odom(t_us, x, reset=0, frame=None, q=None):
    ml = mavlink()
    m = ml.MAVLink_odometry_message(t_us, ml.MAV_FRAME_LOCAL_NED if frame is None else frame, ml.MAV_FRAME_BODY_FRD,
                                    x, 0, -1, list(yaw_q(0) if q is None else q), 0, 0, 0, 0, 0, 0,
                                    [math.nan] + [0] * 20, [math.nan] + [0] * 20, reset, 0, 100)
    m.pack(ml.MAVLink(None, srcSystem=1, srcComponent=1))  # sets the source ids
    return m


def test_decoder_frames_resets_and_sources():
    ml = mavlink()
    b = pb.PoseBuffer()
    d = PoseDecoder(b)
    assert d.feed(_odom(1_000_000, 1.0), 50.0) is not None
    assert d.feed(_odom(1_020_000, 1.2), 50.02) is not None
    assert d.timesync.offset_s == pytest.approx(1.0 - 50.0)
    assert d.feed(_odom(1_040_000, 1.4, frame=ml.MAV_FRAME_LOCAL_ENU), 50.04) is None
    assert d.rejected["odometry_frame"] == 1
    d.feed(_odom(1_060_000, 9.0, reset=1), 50.06)
    assert d.discontinuities == 1
    assert b.query(1.05).reason == pb.DISCONTINUITY  # the buffer keeps the autopilot's clock
    assert b.query(1.01).ok
    d.feed(_odom(1_060_000, 9.0, reset=1), 50.07)  # duplicate stamp
    assert d.rejected["out_of_order"] == 1
    # A message from another component (e.g. a companion's own VISION estimate) is ignored.
    m = _odom(1_080_000, 5.0, reset=1)
    m.pack(ml.MAVLink(None, srcSystem=1, srcComponent=197))
    assert d.feed(m, 50.08) is None and d.rejected["foreign_source"] == 1


def test_euler_fallback_matches_quaternion():
    q = euler_to_quat(0.1, -0.2, 2.5)
    R = quat_to_rotation(q)
    # ZYX: R = Rz(yaw) Ry(pitch) Rx(roll)
    cr, sr, cp, sp, cy, sy = math.cos(.1), math.sin(.1), math.cos(-.2), math.sin(-.2), math.cos(2.5), math.sin(2.5)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    np.testing.assert_allclose(R, Rz @ Ry @ Rx, atol=1e-12)


def test_sector_rules():
    cfg = ObstacleConfig(sectors=3, increment_deg=5.0, min_distance_m=0.2, max_distance_m=1.0, step_m=0.1,
                         band_offsets_m=[0.0, 0.3])
    steps = 0.2 + 0.1 * np.arange(9)
    occ = np.zeros((3, 2, 9), bool)
    unk = np.zeros((3, 2, 9), bool)
    occ[0, 1, 4] = True  # sector 0: obstacle at 0.6 m on the upper ray
    unk[1, 0, 2] = True  # sector 1: unknown at 0.4 m, obstacle at 0.8 m behind it on the same ray
    occ[1, 0, 6] = True
    d = sector_distances_cm(occ, unk, steps, cfg)
    assert d.tolist() == [60, UINT16_MAX, 101]
    d2 = sector_distances_cm(occ, unk, steps, ObstacleConfig(**{**cfg.__dict__, "unknown_is_obstacle": True}))
    assert d2.tolist() == [60, 40, 101]
    with pytest.raises(ValueError):
        ObstacleConfig(sectors=73)


def test_obstacle_distances_follow_yaw():
    cfg = ObstacleConfig()
    T = np.eye(4)
    T[:3, :3] = quat_to_rotation(yaw_q(math.pi / 2))  # nose east
    T[:3, 3] = [0, 0, -1]

    def wall_east(p):
        return p[:, 1] >= 2.0, np.zeros(len(p), bool)

    d = obstacle_distances(wall_east, T, cfg)
    assert d[0] == 200  # dead ahead
    assert d[36] == 801  # behind: free to max range
    assert d[18] == 801  # right (south)


def write_tlog(path, style="px4", n=50):
    ml = mavlink()
    mav = ml.MAVLink(None, srcSystem=1, srcComponent=1)
    with open(path, "wb") as f:
        def put(t, msg):
            f.write(struct.pack(">Q", int(t * 1e6)) + msg.pack(mav))

        t_wall = 1.7e9
        put(t_wall, ml.MAVLink_heartbeat_message(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_PX4 if style == "px4"
                                                 else ml.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3))
        for k in range(n):
            tb = 10.0 + 0.02 * k
            tw = t_wall + 0.02 * k + 0.001
            if style == "px4":
                put(tw, ml.MAVLink_odometry_message(int(tb * 1e6), ml.MAV_FRAME_LOCAL_NED, ml.MAV_FRAME_BODY_FRD,
                                                    0.1 * k, 2.0, -1.0, list(yaw_q(0.0)), 0, 0, 0, 0, 0, 0,
                                                    [math.nan] + [0] * 20, [math.nan] + [0] * 20, 0, 0, 100))
            else:
                put(tw, ml.MAVLink_attitude_quaternion_message(int(tb * 1e3), *yaw_q(math.pi / 2), 0, 0, 0, [0, 0, 0, 0]))
                put(tw, ml.MAVLink_local_position_ned_message(int(tb * 1e3), 0.1 * k, 2.0, -1.0, 0, 0, 0))


@pytest.mark.parametrize("style", ["px4", "ardupilot"])
def test_tlog_replay_poses(tmp_path, style):
    from nbx_edge.mavlink.poses import print_poses
    import io

    log = tmp_path / f"{style}.tlog"
    write_tlog(log, style)
    out = io.StringIO()
    assert print_poses(str(log), csv=True, out=out, map_frame="enu") == 0
    rows = [r.split(",") for r in out.getvalue().strip().splitlines()]
    assert rows[0][:4] == ["stamp_s", "x_m", "y_m", "z_m"]
    body = rows[1:]
    assert len(body) == 50 if style == "px4" else len(body) >= 49
    # ENU: x = east = 2, y = north = 0.1 k, z = up = 1
    r = body[10]
    k = 10 if style == "px4" else 10 + (50 - len(body))
    assert float(r[1]) == pytest.approx(2.0) and float(r[2]) == pytest.approx(0.1 * k, abs=1e-4)
    assert float(r[3]) == pytest.approx(1.0)
    assert r[-1] == ("ODOMETRY" if style == "px4" else "LOCAL_POSITION_NED+ATTITUDE_QUATERNION")
    # Stamps: the log's wall clock (autopilot boot time mapped through the one-way bound).
    assert float(body[1][0]) - float(body[0][0]) == pytest.approx(0.02, abs=1e-3)
    assert abs(float(body[0][0]) - 1.7e9) < 1.0


def test_poses_cli_count_and_failure(tmp_path):
    log = tmp_path / "a.tlog"
    write_tlog(log, "px4")
    r = subprocess.run([sys.executable, "-c", CLI, "poses", "--mavlink", str(log), "--count", "5"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) == 6
    empty = tmp_path / "empty.tlog"
    write_tlog(empty, "px4", n=0)
    r = subprocess.run([sys.executable, "-c", CLI, "poses", "--mavlink", str(empty)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no poses decoded" in r.stderr and "px4" in r.stderr


def _stamped(msg, comp=1):
    ml = mavlink()
    msg.pack(ml.MAVLink(None, srcSystem=1, srcComponent=comp))
    return msg


def test_attitude_fallback_and_odometry_preference():
    ml = mavlink()
    b = pb.PoseBuffer()
    d = PoseDecoder(b)
    hb = _stamped(ml.MAVLink_heartbeat_message(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3))
    d.feed(hb, 0.0)
    assert d.vehicle.autopilot == "ardupilot"
    # Only ATTITUDE (Euler): used as the attitude source.
    for k in range(5):
        d.feed(_stamped(ml.MAVLink_attitude_message(1000 + 20 * k, 0.0, 0.0, 0.5, 0, 0, 0)), 10.0 + 0.02 * k)
    ev = d.feed(_stamped(ml.MAVLink_local_position_ned_message(1070, 1.0, 2.0, -3.0, 0, 0, 0)), 10.07)
    assert ev.source == "LOCAL_POSITION_NED+ATTITUDE"
    np.testing.assert_allclose(ev.quaternion, yaw_q(0.5), atol=1e-7)
    q = b.query(1.07)
    assert q.ok and np.allclose(q.quaternion, yaw_q(0.5), atol=1e-7)
    assert b.query(1.05).reason == pb.BEFORE_HISTORY  # no position before 1.07 s
    # Once ATTITUDE_QUATERNION arrives, ATTITUDE is ignored.
    d.feed(_stamped(ml.MAVLink_attitude_quaternion_message(1100, *yaw_q(0.2), 0, 0, 0, [0, 0, 0, 0])), 10.10)
    d.feed(_stamped(ml.MAVLink_attitude_message(1120, 0.0, 0.0, 2.0, 0, 0, 0)), 10.12)
    np.testing.assert_allclose(d._last_attitude[1], yaw_q(0.2), atol=1e-7)
    assert b.query(1.11).reason == pb.NOT_YET  # the Euler sample at 1.12 was not stored
    # ODOMETRY arriving: the LOCAL_POSITION_NED pair is then ignored (one consistent source).
    d.feed(_odom(1_140_000, 7.0), 10.14)
    assert d.feed(_stamped(ml.MAVLink_local_position_ned_message(1160, 99.0, 0, 0, 0, 0, 0)), 10.16) is None
    assert b.query(1.14).position_ned[0] == pytest.approx(7.0)
