"""Pose messages -> :class:`PoseBuffer` samples on our clock.

PX4: ODOMETRY (frame_id MAV_FRAME_LOCAL_NED or LOCAL_FRD, child_frame_id MAV_FRAME_BODY_FRD;
a change of reset_counter is a discontinuity). ArduPilot: LOCAL_POSITION_NED +
ATTITUDE_QUATERNION, with ATTITUDE (Euler angles) as fallback when no quaternion arrives.
ODOMETRY wins when both kinds arrive. The buffer keeps the autopilot's own stamps (time_usec /
time_boot_ms, seconds): they are monotonic per stream, and the link maps a frame's stamp to that
clock at query time with the best :class:`TimeSync` estimate so far. A stamp going back by more
than ``reboot_s`` starts a reboot candidate: it and the stamps that follow it on the restarted clock
are held back; once they span ``reboot_confirm_s`` (autopilot time) with no message continuing the
old clock, it is a reboot (new epoch, time sync reset, the held samples applied in order). A message
continuing the old clock first shows that the held ones were late (reordered): they are dropped as
out of order and the pose history is kept. Only the autopilot's messages are used.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from nbx_edge.mavlink.connection import mavlink
from nbx_edge.mavlink.pose_buffer import PoseBuffer
from nbx_edge.mavlink.timesync import TimeSync

POSE_MESSAGES = ("ODOMETRY", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE")
AUTOPILOT_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1


@dataclass(frozen=True)
class PoseEvent:
    """One decoded pose (for ``nbx-edge poses``): stamp on our clock (mapped when decoded; the
    autopilot's in ``remote_s``), NED position, FRD->NED quaternion."""

    stamp_s: float
    position_ned: np.ndarray
    quaternion: np.ndarray
    source: str
    epoch: int
    remote_s: float = 0.0


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(w, x, y, z) for MAVLink ATTITUDE angles (ZYX: yaw, then pitch, then roll; FRD -> NED)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


@dataclass
class Vehicle:
    system_id: int
    component_id: int
    autopilot: str  # "px4", "ardupilot" or "other"


def autopilot_kind(autopilot: int) -> str:
    ml = mavlink()
    if autopilot == ml.MAV_AUTOPILOT_PX4:
        return "px4"
    if autopilot == ml.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    return "other"


class PoseDecoder:
    """Feeds pose messages into a :class:`PoseBuffer`; counts what it rejects and why."""

    def __init__(self, buffer: PoseBuffer, timesync: TimeSync | None = None, reboot_s: float = 0.5,
                 quaternion_timeout_s: float = 2.0, odometry_timeout_s: float = 1.0, reboot_confirm_s: float = 0.1):
        self.buffer = buffer
        self.timesync = timesync or TimeSync()
        self.reboot_s = reboot_s
        self.reboot_confirm_s = reboot_confirm_s
        self.quaternion_timeout_s = quaternion_timeout_s
        self.odometry_timeout_s = odometry_timeout_s
        self.vehicle: Vehicle | None = None
        self.epoch = 0
        self.discontinuities = 0
        self.rejected: Counter = Counter()
        self.received: Counter = Counter()
        self.last_receive_s: dict[str, float] = {}
        self._last_remote: dict[str, float] = {}
        self._held: dict[str, list] = {}  # per stream: [(remote_s, receive_s, apply)] on a restarted clock
        self._reset_counter: int | None = None
        self._last_attitude: tuple[float, np.ndarray] | None = None

    # -- vehicle -----------------------------------------------------------------------------
    def on_heartbeat(self, msg) -> None:
        ml = mavlink()
        if msg.autopilot == ml.MAV_AUTOPILOT_INVALID or msg.type in (ml.MAV_TYPE_GCS, ml.MAV_TYPE_ONBOARD_CONTROLLER):
            return
        if self.vehicle is None:
            self.vehicle = Vehicle(msg.get_srcSystem(), msg.get_srcComponent(), autopilot_kind(msg.autopilot))
        elif (msg.get_srcSystem(), msg.get_srcComponent()) == (self.vehicle.system_id, self.vehicle.component_id):
            self.vehicle.autopilot = autopilot_kind(msg.autopilot)

    def _from_vehicle(self, msg) -> bool:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.vehicle is None:
            if src[1] != AUTOPILOT_COMPONENT:
                return False
            self.vehicle = Vehicle(src[0], src[1], "other")
            return True
        return src == (self.vehicle.system_id, self.vehicle.component_id)

    # -- time ---------------------------------------------------------------------------------
    def _accept(self, name: str, remote_s: float, receive_s: float, apply):
        """Route one decoded sample by its stamp: ``apply(remote_s)`` now (in order), later (held on a
        possibly restarted clock, see the module docstring) or never (out of order). Returns what
        ``apply`` returned, or None."""
        last = self._last_remote.get(name)
        held = self._held.get(name)
        if held is not None:
            if remote_s > last - self.reboot_s:  # the old clock goes on: the held ones were late
                self.rejected["out_of_order"] += len(held)
                del self._held[name]
            elif remote_s <= held[-1][0]:
                self.rejected["out_of_order"] += 1
                return None
            else:
                held.append((remote_s, receive_s, apply))
                return self._confirm_reboot(name)
        if last is not None and remote_s < last - self.reboot_s:
            self._held[name] = [(remote_s, receive_s, apply)]
            return self._confirm_reboot(name)
        if last is not None and remote_s <= last:
            self.rejected["out_of_order"] += 1
            return None
        self._last_remote[name] = remote_s
        self.timesync.observe(remote_s, receive_s)
        return apply(remote_s)

    def _confirm_reboot(self, name: str):
        """A reboot once the held stamps of `name` span reboot_confirm_s: new epoch, time sync reset,
        the samples held on every stream applied in arrival order (returns the last one's result);
        else None (still held)."""
        held = self._held[name]
        if held[-1][0] - held[0][0] < self.reboot_confirm_s:
            return None
        samples = sorted(((r, n, rc, ap) for n, h in self._held.items() for r, rc, ap in h), key=lambda x: x[2])
        self._held.clear()
        self._discontinuity()
        self.timesync.reset()
        self._last_remote.clear()
        self._reset_counter = None  # the estimator restarted with the autopilot: one discontinuity
        out = None
        for remote_s, n, receive_s, apply in samples:
            self._last_remote[n] = remote_s
            self.timesync.observe(remote_s, receive_s)
            out = apply(remote_s)
        return out

    def _event(self, t: float, p, q, source: str) -> PoseEvent:
        return PoseEvent(self.timesync.to_local(t), p, q, source, self.epoch, t)

    def _discontinuity(self) -> None:
        self.epoch += 1
        self.discontinuities += 1
        self._last_attitude = None

    # -- messages -----------------------------------------------------------------------------
    def feed(self, msg, receive_s: float) -> PoseEvent | None:
        """Decode one message received at ``receive_s`` (our clock); a PoseEvent when a pose completes."""
        name = msg.get_type()
        if name == "HEARTBEAT":
            self.on_heartbeat(msg)
            return None
        if name not in POSE_MESSAGES:
            return None
        if not self._from_vehicle(msg):
            self.rejected["foreign_source"] += 1
            return None
        self.received[name] += 1
        self.last_receive_s[name] = receive_s
        if name == "ODOMETRY":
            return self._odometry(msg, receive_s)
        odometry_live = receive_s - self.last_receive_s.get("ODOMETRY", -math.inf) < self.odometry_timeout_s
        if odometry_live:
            return None  # PX4 sends both kinds; use one consistent source
        if name == "LOCAL_POSITION_NED":
            return self._local_position(msg, receive_s)
        if name == "ATTITUDE_QUATERNION":
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
            return self._attitude(name, msg.time_boot_ms * 1e-3, q, receive_s)
        # ATTITUDE: only while no ATTITUDE_QUATERNION arrives.
        if receive_s - self.last_receive_s.get("ATTITUDE_QUATERNION", -math.inf) < self.quaternion_timeout_s:
            return None
        return self._attitude(name, msg.time_boot_ms * 1e-3, euler_to_quat(msg.roll, msg.pitch, msg.yaw), receive_s)

    def _odometry(self, msg, receive_s: float) -> PoseEvent | None:
        ml = mavlink()
        if msg.frame_id not in (ml.MAV_FRAME_LOCAL_NED, ml.MAV_FRAME_LOCAL_FRD) or msg.child_frame_id not in (
            ml.MAV_FRAME_BODY_FRD, ml.MAV_FRAME_BODY_NED
        ):
            self.rejected["odometry_frame"] += 1
            return None
        p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        q = np.array(msg.q, dtype=np.float64)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5):
            self.rejected["not_finite"] += 1
            return None
        return self._accept("ODOMETRY", msg.time_usec * 1e-6, receive_s,
                            lambda t: self._apply_odometry(t, p, q / np.linalg.norm(q), int(msg.reset_counter)))

    def _apply_odometry(self, t: float, p: np.ndarray, q: np.ndarray, reset_counter: int) -> PoseEvent:
        if self._reset_counter is not None and reset_counter != self._reset_counter:
            self._discontinuity()  # EKF reset (a late message's old counter never gets here: out of order)
        self._reset_counter = reset_counter
        self.buffer.add_pose(t, p, q, self.epoch)
        return self._event(t, p, q, "ODOMETRY")

    def _local_position(self, msg, receive_s: float) -> PoseEvent | None:
        p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        if not np.all(np.isfinite(p)):
            self.rejected["not_finite"] += 1
            return None
        return self._accept("LOCAL_POSITION_NED", msg.time_boot_ms * 1e-3, receive_s,
                            lambda t: self._apply_position(t, p))

    def _apply_position(self, t: float, p: np.ndarray) -> PoseEvent | None:
        self.buffer.add_position(t, p, self.epoch)
        if self._last_attitude is None or abs(t - self._last_attitude[0]) > self.buffer.max_gap_s:
            return None
        src = "LOCAL_POSITION_NED+" + ("ATTITUDE_QUATERNION" if "ATTITUDE_QUATERNION" in self.last_receive_s else "ATTITUDE")
        return self._event(t, p, self._last_attitude[1], src)

    def _attitude(self, name: str, remote_s: float, q: np.ndarray, receive_s: float) -> None:
        if not (np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5):
            self.rejected["not_finite"] += 1
            return None
        return self._accept(name, remote_s, receive_s, lambda t: self._apply_attitude(t, q / np.linalg.norm(q)))

    def _apply_attitude(self, t: float, q: np.ndarray) -> None:
        self.buffer.add_attitude(t, q, self.epoch)
        self._last_attitude = (t, q)
        return None
