"""A simulated autopilot process speaking real MAVLink 2 (for ``nbx-edge demo`` and the tests).

It flies a recorded trajectory on its own boot clock and behaves like PX4 (``--style px4``:
ODOMETRY, frame LOCAL_NED / BODY_FRD) or ArduPilot (``--style ardupilot``: LOCAL_POSITION_NED +
ATTITUDE_QUATERNION), sending nothing but HEARTBEAT until asked with
MAV_CMD_SET_MESSAGE_INTERVAL (answered with COMMAND_ACK). It answers TIMESYNC, and records what
the companion sent (heartbeats, OBSTACLE_DISTANCE, requests) to a JSON file at exit (SIGTERM) and
every second. Faults for tests: ``--drop-streams-at`` (forget all requested rates),
``--reset-at`` (ODOMETRY reset_counter++ with a 5 m position jump), ``--reboot-at`` (boot clock
restarts from 0).

Trajectory file (.npz): ``t_s`` [N] flight time, ``p_ned`` [N,3] metres, ``q`` [N,4] (w,x,y,z)
body FRD -> NED. Flight time 0 is ``--t0`` on CLOCK_MONOTONIC (shared by all processes), or the
number written to ``--t0-file`` (the vehicle hovers at the start until that file appears).

    python -m nbx_edge.mavlink.sim_autopilot --connect udpout:127.0.0.1:14550 --trajectory t.npz
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import time

import numpy as np

from nbx_edge.frames import quat_slerp
from nbx_edge.mavlink.connection import mavlink, mavutil

STREAMABLE = {331: "ODOMETRY", 32: "LOCAL_POSITION_NED", 31: "ATTITUDE_QUATERNION", 30: "ATTITUDE"}


def sample_trajectory(traj: dict, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(p_ned [3], q [4]) at flight time t; holds the ends outside the recorded span."""
    ts = traj["t_s"]
    t = float(np.clip(t, ts[0], ts[-1]))
    i = int(np.searchsorted(ts, t, side="right"))
    i = min(max(i, 1), len(ts) - 1)
    a = 0.0 if ts[i] == ts[i - 1] else (t - ts[i - 1]) / (ts[i] - ts[i - 1])
    a = float(np.clip(a, 0.0, 1.0))
    p = (1 - a) * traj["p_ned"][i - 1] + a * traj["p_ned"][i]
    q = quat_slerp(traj["q"][i - 1], traj["q"][i], a)
    return p, q


def quat_to_euler(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return float(roll), float(pitch), float(yaw)


class SimAutopilot:
    def __init__(self, args):
        self.args = args
        with np.load(args.trajectory) as z:
            self.traj = {k: np.asarray(z[k], dtype=np.float64) for k in ("t_s", "p_ned", "q")}
        self.ml = mavlink()
        self.link = mavutil().mavlink_connection(args.connect, source_system=args.system_id, source_component=1, dialect="common")
        start = time.monotonic()
        self.t0 = args.t0 if args.t0 is not None else (math.inf if args.t0_file else start)
        # The autopilot booted boot_offset_s before the flight (or before it started, while it
        # waits for --t0-file).
        self.boot = (self.t0 if math.isfinite(self.t0) else start) - args.boot_offset_s
        self.first_boot = self.boot     # the boot before a --reboot-at fault (self.boot moves there)
        self.intervals: dict[int, float] = {mid: 0.0 for mid in STREAMABLE}
        if args.stream_rate_hz > 0:
            for mid in self._native():
                self.intervals[mid] = 1.0 / args.stream_rate_hz
        self.next_send: dict[int, float] = {}
        self.reset_counter = 0
        self.faults_done: set[str] = set()
        self.record = {
            "style": args.style,
            "heartbeats": 0,
            "heartbeat": None,
            "all_mavlink2": True,
            "obstacle_distance": 0,
            "obstacle_distance_first_s": None,
            "obstacle_distance_last_s": None,
            "last_obstacle_distance": None,
            "requests": [],
            "timesync_answered": 0,
            "sent": {},
        }
        self.stop = False

    def _native(self):
        return (331,) if self.args.style == "px4" else (32, 31)

    def boot_s(self, now: float) -> float:
        return now - self.boot

    def _after(self, fault_at, t_flight: float) -> bool:
        return fault_at is not None and math.isfinite(self.t0) and t_flight >= fault_at

    def send_stream(self, mid: int, when: float) -> None:
        """Send message ``mid`` describing the vehicle at time ``when`` (our clock), stamped with
        the autopilot clock of that instant; faults apply by flight time, so they are exact."""
        ml, mav = self.ml, self.link.mav
        t_flight = when - self.t0
        p, q = sample_trajectory(self.traj, t_flight)
        reset = self._after(self.args.reset_at, t_flight)
        self.reset_counter = int(reset)
        p = p + (np.array([5.0, 0.0, 0.0]) if reset else 0.0)
        # by the message's own instant: a message due before the reboot but sent late, after faults()
        # moved self.boot, keeps the first boot's clock (not a negative time on the new one)
        tb = when - (self.t0 + self.args.reboot_at) if self._after(self.args.reboot_at, t_flight) else when - self.first_boot
        if mid == 331:
            nan9 = [float("nan")] + [0.0] * 20
            mav.send(ml.MAVLink_odometry_message(
                int(tb * 1e6), ml.MAV_FRAME_LOCAL_NED, ml.MAV_FRAME_BODY_FRD, *p, list(q), 0, 0, 0, 0, 0, 0,
                nan9, nan9, self.reset_counter, ml.MAV_ESTIMATOR_TYPE_NAIVE, 100))
        elif mid == 32:
            mav.send(ml.MAVLink_local_position_ned_message(int(tb * 1e3), *p, 0, 0, 0))
        elif mid == 31:
            mav.send(ml.MAVLink_attitude_quaternion_message(int(tb * 1e3), *q, 0, 0, 0, [0, 0, 0, 0]))
        elif mid == 30:
            mav.send(ml.MAVLink_attitude_message(int(tb * 1e3), *quat_to_euler(q), 0, 0, 0))
        name = STREAMABLE[mid]
        self.record["sent"][name] = self.record["sent"].get(name, 0) + 1

    def handle(self, msg, now: float) -> None:
        ml, name = self.ml, msg.get_type()
        if name == "BAD_DATA":
            return
        if msg.get_msgbuf()[0] != 253:
            self.record["all_mavlink2"] = False
        if name == "HEARTBEAT":
            self.record["heartbeats"] += 1
            self.record["heartbeat"] = dict(
                system=msg.get_srcSystem(), component=msg.get_srcComponent(), type=msg.type, autopilot=msg.autopilot
            )
        elif name == "TIMESYNC" and msg.tc1 == 0:
            self.link.mav.send(ml.MAVLink_timesync_message(int(self.boot_s(now) * 1e9), msg.ts1))
            self.record["timesync_answered"] += 1
        elif name == "COMMAND_LONG" and msg.command == ml.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval_us = int(msg.param1), msg.param2
            ok = mid in STREAMABLE
            if ok:
                self.intervals[mid] = 0.0 if interval_us < 0 else (1.0 / 50 if interval_us == 0 else interval_us * 1e-6)
            self.record["requests"].append(dict(t=now - self.t0 if math.isfinite(self.t0) else None, id=mid, interval_us=interval_us))
            self.link.mav.send(ml.MAVLink_command_ack_message(
                msg.command, ml.MAV_RESULT_ACCEPTED if ok else ml.MAV_RESULT_UNSUPPORTED))
        elif name == "OBSTACLE_DISTANCE":
            r = self.record
            r["obstacle_distance"] += 1
            r["obstacle_distance_first_s"] = r["obstacle_distance_first_s"] or now
            r["obstacle_distance_last_s"] = now
            r["last_obstacle_distance"] = dict(
                system=msg.get_srcSystem(), component=msg.get_srcComponent(), time_usec=msg.time_usec,
                sensor_type=msg.sensor_type, distances=list(msg.distances), increment=msg.increment,
                min_distance=msg.min_distance, max_distance=msg.max_distance, increment_f=msg.increment_f,
                angle_offset=msg.angle_offset, frame=msg.frame)

    def _poll_t0_file(self) -> None:
        if math.isfinite(self.t0) or not self.args.t0_file or not os.path.exists(self.args.t0_file):
            return
        try:
            self.t0 = float(open(self.args.t0_file).read())
        except ValueError:
            pass  # partially written: next time

    def faults(self, now: float) -> None:
        t, a = now - self.t0, self.args
        if a.drop_streams_at is not None and t >= a.drop_streams_at and "drop" not in self.faults_done:
            self.faults_done.add("drop")
            self.intervals = {mid: 0.0 for mid in STREAMABLE}
        if a.reboot_at is not None and t >= a.reboot_at and "reboot" not in self.faults_done:
            self.faults_done.add("reboot")
            self.boot = self.t0 + a.reboot_at  # boot clock restarts from 0 at exactly that flight time

    def write_record(self) -> None:
        if not self.args.record:
            return
        tmp = self.args.record + ".tmp"
        with open(tmp, "w") as f:
            json.dump(self.record, f)
        os.replace(tmp, self.args.record)

    def run(self) -> None:
        ml = self.ml
        end = time.monotonic() + self.args.duration
        next_hb = next_rec = 0.0
        while not self.stop and time.monotonic() < end:
            now = time.monotonic()
            if now >= next_hb:
                self.link.mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR,
                                             ml.MAV_AUTOPILOT_PX4 if self.args.style == "px4" else ml.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, ml.MAV_STATE_ACTIVE)
                next_hb = now + 1.0
            self._poll_t0_file()
            self.faults(now)
            for mid, period in self.intervals.items():
                if period <= 0:
                    continue
                due = self.next_send.get(mid, now)
                missed = 0
                while now >= due and missed < 50:  # late (descheduled): send what was due, as it was
                    self.send_stream(mid, due)
                    due += period
                    missed += 1
                self.next_send[mid] = max(due, now - period)
            while (msg := self.link.recv_msg()) is not None:
                self.handle(msg, time.monotonic())
            if now >= next_rec:
                self.write_record()
                next_rec = now + 1.0
            due = [next_hb, next_rec] + [self.next_send.get(m, now) for m, per in self.intervals.items() if per > 0]
            self.link.select(min(0.02, max(0.0, min(due) - time.monotonic())))
        self.write_record()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", required=True, help="pymavlink connection, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--trajectory", required=True)
    p.add_argument("--style", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--system-id", type=int, default=1)
    p.add_argument("--t0", type=float, default=None, help="CLOCK_MONOTONIC seconds of flight time 0")
    p.add_argument("--t0-file", default=None, help="read t0 from this file once it appears (hover until then)")
    p.add_argument("--boot-offset-s", type=float, default=7.25)
    p.add_argument("--stream-rate-hz", type=float, default=0.0, help="stream the native pose messages unasked")
    p.add_argument("--duration", type=float, default=120.0)
    p.add_argument("--record", default=None, help="JSON file for what the companion sent")
    p.add_argument("--drop-streams-at", type=float, default=None)
    p.add_argument("--reset-at", type=float, default=None)
    p.add_argument("--reboot-at", type=float, default=None)
    args = p.parse_args(argv)
    sim = SimAutopilot(args)

    def _stop(*_):
        sim.stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    sim.run()


if __name__ == "__main__":
    main()
