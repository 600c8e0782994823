"""MAVLink fault injection over real loopback UDP (pymavlink both ends): garbage datagrams, bad
CRCs, other system ids, duplicate and out-of-order stamps, an EKF reset (ODOMETRY reset_counter),
an autopilot reboot (boot clock going back), link loss and return, stale TIMESYNC answers.
Poses are never interpolated across a discontinuity; frames without a trustworthy pose are
dropped and counted; the run recovers by itself."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from nbx_edge.mavlink import pose_buffer as pb
from nbx_edge.mavlink.link import MavlinkConfig, MavlinkLink

from fault_helpers import Injector, make_edge, run_with_injector, sleep_until

WILD = np.array([1000.0, -1000.0, 50.0])  # what a fault carries: must never reach the buffer


def truth(t):
    """Test trajectory (NED, m) at autopilot time t (s): straight line, 0.5 m/s north."""
    return np.array([0.5 * t, 0.2 * t, -1.5])


def _drain(link, seconds=0.3):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        link.poll(0.02)


def test_link_survives_garbage_crc_foreign_duplicates_reorder(tmp_path):
    rng = np.random.default_rng(0)
    link = MavlinkLink("udpin:127.0.0.1:0", MavlinkConfig(request_streams=False))
    inj = Injector(link.link.port.getsockname()[1])
    faults = {"garbage": 0, "bad_crc": 0, "foreign": 0, "duplicate": 0, "out_of_order": 0, "gcs_heartbeat": 0,
              "stale_timesync": 0}
    try:
        inj.heartbeat(gcs=True, system_id=255)  # a ground station: not the vehicle
        faults["gcs_heartbeat"] += 1
        inj.heartbeat()
        _drain(link, 0.2)
        assert link.decoder.vehicle.system_id == 1
        # A stale TIMESYNC answer (from before a reboot, to nobody's request): must be ignored.
        inj.conn.mav.timesync_send(123_456_789, 42)
        faults["stale_timesync"] += 1
        good = []
        for k in range(300):
            t = 10.0 + 0.02 * k
            buf = inj.odometry(t, truth(t))
            good.append(t)
            if k % 5 == 1:
                inj.garbage(rng); faults["garbage"] += 1
            if k % 7 == 2:
                inj.bad_crc(t + 0.01, WILD); faults["bad_crc"] += 1
            if k % 11 == 3:
                inj.odometry(t + 0.01, WILD, system_id=2); faults["foreign"] += 1
            if k % 13 == 4:
                inj.conn.write(buf); faults["duplicate"] += 1
            if k % 17 == 5 and k > 5:
                inj.odometry(t - 0.05, WILD); faults["out_of_order"] += 1
            if k % 20 == 0:
                link.poll(0.01)
        _drain(link, 0.5)
        d = link.decoder
        assert link.timesync.round_trips == 0  # the stale answer did not become a clock estimate
        assert d.received["ODOMETRY"] >= 0.9 * len(good)  # a garbage datagram may eat its neighbour
        assert d.rejected["foreign_source"] >= 0.7 * faults["foreign"]
        assert d.rejected["out_of_order"] >= 0.7 * (faults["duplicate"] + faults["out_of_order"])
        assert d.discontinuities == 0 and d.epoch == 0
        # Everything the buffer holds is the true trajectory: no fault leaked in.
        last = link.buffer.latest_stamp
        assert last >= good[-10]
        ts = np.linspace(good[0], last, 400)
        for t in ts:
            q = link.buffer.query(t)
            if q.reason == pb.GAP:  # two neighbours lost to garbage resync: refused, not guessed
                continue
            assert q.ok, q.reason
            np.testing.assert_allclose(q.position_ned, truth(t), atol=1e-5)
        assert link.buffer.query(last + 0.01).reason == pb.NOT_YET  # never extrapolated
        print("mavlink faults injected:", faults, "rejected:", dict(d.rejected))
    finally:
        inj.close()
        link.stop()


def test_reset_reboot_and_link_loss_in_the_buffer():
    link = MavlinkLink("udpin:127.0.0.1:0", MavlinkConfig(request_streams=False))
    inj = Injector(link.link.port.getsockname()[1])
    try:
        inj.heartbeat()
        for k in range(50):  # 1 s of poses at 50 Hz
            inj.odometry(20.0 + 0.02 * k, truth(20.0 + 0.02 * k))
        # EKF reset: reset_counter 0 -> 1 and a 5 m jump of the estimate.
        jump = np.array([5.0, 0.0, 0.0])
        for k in range(50, 100):
            t = 20.0 + 0.02 * k
            inj.odometry(t, truth(t) + jump, reset=1)
        _drain(link, 0.4)
        b = link.buffer
        assert link.decoder.discontinuities == 1
        assert b.query(20.0 + 0.02 * 49.5).reason == pb.DISCONTINUITY  # straddles the reset
        np.testing.assert_allclose(b.query(20.5).position_ned, truth(20.5), atol=1e-6)
        np.testing.assert_allclose(b.query(21.5).position_ned, truth(21.5) + jump, atol=1e-6)
        # A late (reordered) pre-reset message: old stamp, old reset_counter: no new reset.
        inj.odometry(20.0 + 0.02 * 85.5, WILD, reset=0)  # 0.27 s late (< reboot_s)
        _drain(link, 0.2)
        assert link.decoder.discontinuities == 1 and link.decoder.rejected["out_of_order"] == 1
        # Link loss: 0.6 s of silence, then the stream returns.
        for k in range(130, 160):
            t = 20.0 + 0.02 * k
            inj.odometry(t, truth(t) + jump, reset=1)
        _drain(link, 0.3)
        assert b.query(20.0 + 0.02 * 115).reason == pb.GAP
        assert b.query(20.0 + 0.02 * 145).ok
        # The boot clock jumps 10 s ahead (a time jump): no pose is made up for the jump.
        for k in range(160, 170):
            t = 30.0 + 0.02 * k
            inj.odometry(t, truth(t) + jump, reset=1)
        _drain(link, 0.2)
        assert b.query(25.0).reason == pb.GAP and b.query(30.0 + 0.02 * 165).ok
        # Autopilot reboot: the boot clock restarts at 0.3 s (time_boot_ms goes back) and so does
        # reset_counter: one discontinuity, not two.
        for k in range(50):
            t = 0.3 + 0.02 * k
            inj.odometry(t, truth(t), reset=0)
        _drain(link, 0.3)
        d = link.decoder
        assert d.discontinuities == 2 and d.epoch == 2
        assert b.query(20.0 + 0.02 * 145).reason == pb.NOT_YET  # the old clock's samples are gone
        assert b.query(0.2).reason == pb.BEFORE_HISTORY
        np.testing.assert_allclose(b.query(0.55).position_ned, truth(0.55), atol=1e-6)
    finally:
        inj.close()
        link.stop()


def test_messages_later_than_reboot_s_are_no_reboot():
    """Reordered messages more than reboot_s late (a second radio path) are dropped as out of
    order; the pose history stays (it used to be cleared as if the autopilot had rebooted)."""
    link = MavlinkLink("udpin:127.0.0.1:0", MavlinkConfig(request_streams=False))
    inj = Injector(link.link.port.getsockname()[1])
    try:
        inj.heartbeat()
        for k in range(100):  # 2 s at 50 Hz
            inj.odometry(20.0 + 0.02 * k, truth(20.0 + 0.02 * k))
        _drain(link, 0.3)
        inj.odometry(20.0 + 0.02 * 40, WILD)  # 1.2 s late
        inj.odometry(20.0 + 0.02 * 41, WILD)  # and its successor, also late
        for k in range(100, 150):
            inj.odometry(20.0 + 0.02 * k, truth(20.0 + 0.02 * k))
        _drain(link, 0.3)
        d, b = link.decoder, link.buffer
        assert d.discontinuities == 0 and d.epoch == 0
        assert d.rejected["out_of_order"] == 2
        for t in (20.5, 20.81, 21.99, 22.5):  # before, at, across and after the late ones
            q = b.query(t)
            assert q.ok, (t, q.reason)
            np.testing.assert_allclose(q.position_ned, truth(t), atol=1e-6)
    finally:
        inj.close()
        link.stop()


# --- a whole run: depth over a FIFO, poses from the injector, faults on the link ----------------
OFFSET_S = 1000.0  # autopilot boot clock = our clock + 1000 s


@pytest.fixture(scope="module")
def edge():
    return make_edge(decode_max_voxels_per_frame=1)  # bounded per-frame cost on a busy machine


DT = 0.02
K_RESET, K_LOSS, K_BACK, K_REBOOT, K_END = 75, 150, 190, 240, 300  # pose samples (50 Hz)
JUMP = np.array([5.0, 0.0, 0.0])


def _flight_truth(ft):
    """(position NED at flight time ft) for the faulty flight below."""
    p = truth(ft)
    return p + JUMP if ft >= K_RESET * DT else p


def _faulty_poses(inj, t0):
    inj.heartbeat()
    rng = np.random.default_rng(1)
    for k in range(K_END):
        if K_LOSS <= k < K_BACK:
            continue  # link lost for 0.8 s
        sleep_until(t0 + k * DT)
        ft = k * DT
        if k < K_REBOOT:
            remote, reset = OFFSET_S + ft, int(k >= K_RESET)
        else:  # rebooted: boot clock restarts at 0.1 s, estimator from scratch
            remote, reset = 0.1 + (k - K_REBOOT) * DT, 0
        inj.odometry(remote, _flight_truth(ft), reset=reset)
        if k % 3 == 0:
            inj.garbage(rng)
        if k % 10 == 0:
            inj.heartbeat()
            inj.odometry(remote, WILD, system_id=7)


def test_run_drops_untrustworthy_frames_and_recovers(tmp_path, edge):
    # Frames at 4 Hz, plus one stamped between the last pre-reset and the first post-reset pose
    # and one between the last pre-reboot and the first post-reboot pose.
    ft = sorted([0.25 * i for i in range(1, 24)] + [(K_RESET - 0.5) * DT, (K_REBOOT - 0.5) * DT])
    summary, runner, t0 = run_with_injector(tmp_path, edge, _faulty_poses, ft, duration_s=8.0)
    dropped = summary["frames_dropped"]
    mav = summary["mavlink"]
    print("run summary:", {k: summary[k] for k in ("frames", "frames_received", "frames_dropped")}, mav)
    assert summary["frames_received"] == len(ft)
    assert mav["pose_discontinuities"] == 2
    assert mav["pose_rejected"].get("foreign_source", 0) >= 20
    # The straddling frames and the ones in the silent window have no pose.
    assert dropped.get("discontinuity", 0) + dropped.get("before_history", 0) >= 2
    lost = [f for f in ft if (K_LOSS - 1) * DT < f < K_BACK * DT]
    assert dropped.get("gap", 0) + dropped.get("no_pose_after_frame", 0) >= len(lost)
    assert summary["frames"] + sum(dropped.values()) == summary["frames_received"]
    # Every pose used is the truth at the frame's stamp (to the clock-mapping error): no frame
    # was posed across the reset, the loss or the reboot.
    used_ft = []
    for _, stamp, T in runner.poses_used:
        f = stamp - t0
        used_ft.append(f)
        assert np.linalg.norm(T[:3, 3] - _flight_truth(f)) < 0.02, (f, T[:3, 3], _flight_truth(f))
    used_ft = np.array(used_ft)
    # Recovered by itself: frames mapped after the reset, after the loss and after the reboot.
    assert np.any((used_ft > K_RESET * DT) & (used_ft < K_LOSS * DT))
    assert np.any((used_ft > K_BACK * DT) & (used_ft < K_REBOOT * DT))
    assert np.any(used_ft > K_REBOOT * DT + 0.3)


def _diverging_poses(inj, t0):
    """An estimator that diverges for 1 s (3000 km away: outside the voxel lattice), then recovers."""
    inj.heartbeat()
    for k in range(250):
        sleep_until(t0 + k * DT)
        far = 1.0 <= k * DT < 2.0
        reset = int(k * DT >= 1.0) + int(k * DT >= 2.0)
        inj.odometry(OFFSET_S + k * DT, [3e6, 0.0, -1.5] if far else truth(k * DT), reset=reset)


def test_run_survives_a_diverged_estimate(tmp_path, edge):
    ft = [0.25 * i for i in range(1, 19)]
    summary, runner, t0 = run_with_injector(tmp_path, edge, _diverging_poses, ft, duration_s=6.0)
    dropped = summary["frames_dropped"]
    print("diverged-estimate run:", summary["frames"], dropped)
    far = [f for f in ft if 1.0 < f < 2.0]
    assert dropped.get("bad_frame", 0) >= len(far) - 1  # refused by the map, counted, not fatal
    used = np.array([s - t0 for _, s, _ in runner.poses_used])
    assert np.any(used > 2.2) and np.any(used < 1.0)  # mapping before and after
