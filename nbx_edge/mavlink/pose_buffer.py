"""Vehicle pose history and interpolation at depth-frame capture times.

Positions (local NED, metres) and attitudes (unit quaternion w,x,y,z rotating body FRD into NED)
are kept as two time series, because ArduPilot sends them in separate messages with their own
stamps (PX4's ODOMETRY fills both at once). A query at time t interpolates each series between
the samples that bracket t: lerp for position, slerp for attitude. It never extrapolates, never
interpolates across a discontinuity (samples of different ``epoch``: an estimator reset or an
autopilot reboot) and refuses brackets wider than ``max_gap_s`` (a stale pose).
Stamps are seconds on one clock: the link keeps the autopilot's (see MavlinkLink.pose_at).
"""

from __future__ import annotations

import bisect
import threading
from dataclasses import dataclass

import numpy as np

from nbx_edge.frames import make_transform, quat_slerp, quat_to_rotation

# Reasons a query gives no pose; "ok" when it does.
OK = "ok"
NO_POSE = "no_pose"  # nothing received yet
BEFORE_HISTORY = "before_history"  # t is older than the oldest kept sample
NOT_YET = "not_yet"  # t is newer than the newest sample: wait, never extrapolate
GAP = "gap"  # bracketing samples too far apart (stale pose, dropped messages)
DISCONTINUITY = "discontinuity"  # bracketing samples straddle a reset / reboot


@dataclass(frozen=True)
class PoseQuery:
    """Result of :meth:`PoseBuffer.query`: ``T_ned_frd`` [4,4] (None unless reason == "ok")."""

    reason: str
    T_ned_frd: np.ndarray | None = None
    position_ned: np.ndarray | None = None
    quaternion: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.reason == OK


class _Series:
    """Sorted samples (t, value [k], epoch) with bisect lookup and pruning."""

    def __init__(self):
        self.t: list[float] = []
        self.v: list[np.ndarray] = []
        self.epoch: list[int] = []

    def add(self, t: float, value: np.ndarray, epoch: int) -> bool:
        if self.t and t <= self.t[-1]:
            if t == self.t[-1] or epoch == self.epoch[-1]:
                return False  # duplicate or out of order within an epoch: ignore
            # A new epoch whose clock restarted: earlier samples cannot bracket anything later.
            self.t.clear(), self.v.clear(), self.epoch.clear()
        self.t.append(t)
        self.v.append(value)
        self.epoch.append(epoch)
        return True

    def prune(self, t_min: float) -> None:
        i = bisect.bisect_left(self.t, t_min)
        if i > 1:  # keep one sample before t_min so t_min itself stays bracketed
            del self.t[: i - 1], self.v[: i - 1], self.epoch[: i - 1]

    def bracket(self, t: float, max_gap_s: float):
        """(reason, v0, v1, alpha)."""
        if not self.t:
            return NO_POSE, None, None, 0.0
        if t > self.t[-1]:
            return NOT_YET, None, None, 0.0
        if t < self.t[0]:
            return BEFORE_HISTORY, None, None, 0.0
        i = bisect.bisect_left(self.t, t)
        if self.t[i] == t:
            return OK, self.v[i], self.v[i], 0.0
        t0, t1 = self.t[i - 1], self.t[i]
        if self.epoch[i - 1] != self.epoch[i]:
            return DISCONTINUITY, None, None, 0.0
        if t1 - t0 > max_gap_s:
            return GAP, None, None, 0.0
        return OK, self.v[i - 1], self.v[i], (t - t0) / (t1 - t0)


class PoseBuffer:
    """Thread-safe pose history; ``query(t)`` interpolates, never extrapolates."""

    def __init__(self, history_s: float = 30.0, max_gap_s: float = 0.25):
        if history_s <= 0 or max_gap_s <= 0:
            raise ValueError("history_s and max_gap_s must be positive")
        self.history_s = history_s
        self.max_gap_s = max_gap_s
        self._pos = _Series()
        self._att = _Series()
        self._lock = threading.Lock()

    def add_position(self, t: float, position_ned, epoch: int = 0) -> bool:
        p = np.asarray(position_ned, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            return False
        with self._lock:
            ok = self._pos.add(float(t), p, epoch)
            self._pos.prune(t - self.history_s)
        return ok

    def add_attitude(self, t: float, quaternion, epoch: int = 0) -> bool:
        q = np.asarray(quaternion, dtype=np.float64).reshape(4)
        n = np.linalg.norm(q)
        if not np.isfinite(n) or n < 1e-6:
            return False
        with self._lock:
            ok = self._att.add(float(t), q / n, epoch)
            self._att.prune(t - self.history_s)
        return ok

    def add_pose(self, t: float, position_ned, quaternion, epoch: int = 0) -> bool:
        """Both parts at one stamp (ODOMETRY); returns True if both were kept."""
        a = self.add_position(t, position_ned, epoch)
        b = self.add_attitude(t, quaternion, epoch)
        return a and b

    @property
    def latest_stamp(self) -> float | None:
        """Newest time at which both series have a sample (None when either is empty)."""
        with self._lock:
            if not self._pos.t or not self._att.t:
                return None
            return min(self._pos.t[-1], self._att.t[-1])

    def __len__(self) -> int:
        with self._lock:
            return min(len(self._pos.t), len(self._att.t))

    def query(self, t: float) -> PoseQuery:
        """Pose at time ``t`` (seconds, the buffer's clock): lerp position, slerp attitude."""
        with self._lock:
            rp, p0, p1, ap = self._pos.bracket(t, self.max_gap_s)
            rq, q0, q1, aq = self._att.bracket(t, self.max_gap_s)
        for reason in (NO_POSE, DISCONTINUITY, GAP, BEFORE_HISTORY, NOT_YET):
            if reason in (rp, rq):
                return PoseQuery(reason)
        p = (1.0 - ap) * p0 + ap * p1
        q = quat_slerp(q0, q1, aq) if aq > 0 else q0
        return PoseQuery(OK, make_transform(quat_to_rotation(q), p), p, q)
