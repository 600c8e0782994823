"""The companion side of a MAVLink link: receive loop, heartbeat, stream requests, TIMESYNC.

:class:`MavlinkLink` owns one pymavlink connection and keeps a :class:`PoseBuffer` filled. It
asks the autopilot for the pose messages with MAV_CMD_SET_MESSAGE_INTERVAL (PX4: ODOMETRY,
ArduPilot: LOCAL_POSITION_NED + ATTITUDE_QUATERNION) and asks again whenever one stops arriving.
Run it with :meth:`poll` from your loop or :meth:`start` as a background thread. On a ``.tlog``
replay it only reads (stamps are the log's receive times).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

from nbx_edge.mavlink.connection import Heartbeat, LinkConfig, is_log, mavlink, open_link
from nbx_edge.mavlink.decode import PoseDecoder
from nbx_edge.mavlink.pose_buffer import PoseBuffer
from nbx_edge.mavlink.timesync import TimeSync

log = logging.getLogger(__name__)

MESSAGE_IDS = {"ODOMETRY": 331, "LOCAL_POSITION_NED": 32, "ATTITUDE_QUATERNION": 31, "ATTITUDE": 30}
WANTED = {
    "px4": ("ODOMETRY",),
    "ardupilot": ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"),
    "other": ("ODOMETRY", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"),
}
FALLBACK = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION")


@dataclass
class MavlinkConfig:
    """Link behaviour; rates in Hz, times in seconds."""

    system_id: int = 0  # 0: use the vehicle's
    component_id: int = 196  # MAV_COMP_ID_OBSTACLE_AVOIDANCE
    baud: int = 921600
    pose_rate_hz: float = 50.0
    stream_timeout_s: float = 1.0  # a wanted message silent this long is requested again
    request_period_s: float = 1.0
    timesync_period_s: float = 1.0
    heartbeat_period_s: float = 1.0
    pose_history_s: float = 30.0
    pose_max_gap_s: float = 0.25
    request_streams: bool = True


@dataclass
class LinkStats:
    requests: Counter = field(default_factory=Counter)
    acks: Counter = field(default_factory=Counter)
    messages: int = 0


class MavlinkLink:
    def __init__(self, conn: str, config: MavlinkConfig | None = None, buffer: PoseBuffer | None = None):
        self.config = config or MavlinkConfig()
        self.conn = conn
        self.replay = is_log(conn)
        c = self.config
        self.link = open_link(conn, LinkConfig(c.system_id, c.component_id, c.baud, c.heartbeat_period_s))
        self.buffer = buffer or PoseBuffer(c.pose_history_s, c.pose_max_gap_s)
        self.timesync = TimeSync()
        self.decoder = PoseDecoder(self.buffer, self.timesync)
        self.heartbeat = Heartbeat(self.link, c.heartbeat_period_s)
        self.stats = LinkStats()
        self._send_lock = threading.Lock()
        self._last_request: dict[str, float] = {}
        self._next_timesync = 0.0
        self._timesyncs_sent = 0
        self._timesync_pending: deque[int] = deque(maxlen=16)  # ts1 of our recent requests
        self._start = time.monotonic()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.ended = False  # end of a replayed log
        self.on_pose = None  # optional callback(PoseEvent)

    # -- sending ----------------------------------------------------------------------------------
    def send(self, msg) -> None:
        """Send a pymavlink message object (thread-safe)."""
        if self.replay:
            return
        with self._send_lock:
            self.link.mav.send(msg)

    def _target(self) -> tuple[int, int]:
        v = self.decoder.vehicle
        return (v.system_id, v.component_id) if v else (1, 1)

    def _periodic(self, now: float) -> None:
        if self.replay:
            return
        v = self.decoder.vehicle
        if v is not None and self.config.system_id == 0 and self.link.mav.srcSystem != v.system_id:
            self.link.mav.srcSystem = v.system_id  # appear as part of the vehicle
        with self._send_lock:
            self.heartbeat.poll(now)
        if now >= self._next_timesync:
            ml = mavlink()
            ts1 = time.monotonic_ns()
            self._timesync_pending.append(ts1)
            self.send(ml.MAVLink_timesync_message(0, ts1))
            self._timesyncs_sent += 1
            period = self.config.timesync_period_s
            self._next_timesync = now + (period / 5 if self._timesyncs_sent < 5 else period)
        if self.config.request_streams:
            self._request_streams(now)

    def wanted_messages(self) -> tuple[str, ...]:
        v = self.decoder.vehicle
        wanted = WANTED[v.autopilot if v else "other"]
        if wanted == ("ODOMETRY",) and self.stats.requests["ODOMETRY"] >= 3 and not self.decoder.received["ODOMETRY"]:
            wanted = wanted + FALLBACK  # PX4 that will not send ODOMETRY: use the ArduPilot pair
        return wanted

    def _request_streams(self, now: float) -> None:
        if self.decoder.vehicle is None and now - self._start < 2.0:
            return  # wait briefly for a heartbeat to learn the autopilot type
        ml = mavlink()
        sysid, compid = self._target()
        for name in self.wanted_messages():
            last_rx = self.decoder.last_receive_s.get(name, -math.inf)
            if now - last_rx < self.config.stream_timeout_s:
                continue
            if now - self._last_request.get(name, -math.inf) < self.config.request_period_s:
                continue
            interval_us = 1e6 / self.config.pose_rate_hz
            self.send(
                ml.MAVLink_command_long_message(
                    sysid, compid, ml.MAV_CMD_SET_MESSAGE_INTERVAL, 0, MESSAGE_IDS[name], interval_us, 0, 0, 0, 0, 0
                )
            )
            self._last_request[name] = now
            self.stats.requests[name] += 1
            if self.stats.requests[name] > 1:
                log.info("re-requesting %s at %.0f Hz (silent for %.1f s)", name, self.config.pose_rate_hz, now - last_rx if last_rx > -math.inf else math.inf)

    # -- receiving --------------------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.05) -> int:
        """Handle incoming messages for up to ``timeout_s``; returns how many arrived."""
        deadline = time.monotonic() + timeout_s
        n = 0
        while True:
            now = time.monotonic()
            self._periodic(now)
            msg = self.link.recv_match(blocking=not self.replay, timeout=max(0.0, min(0.02, deadline - now)))
            if msg is None:
                if self.replay:
                    self.ended = True
                    return n
            else:
                n += 1
                self._handle(msg)
            if time.monotonic() >= deadline:
                return n

    def _handle(self, msg) -> None:
        name = msg.get_type()
        if name == "BAD_DATA":
            return
        self.stats.messages += 1
        receive_s = getattr(msg, "_timestamp", None) if self.replay else time.monotonic()
        if name == "TIMESYNC" and not self.replay:
            self._timesync(msg)
            return
        if name == "COMMAND_ACK" and msg.command == mavlink().MAV_CMD_SET_MESSAGE_INTERVAL:
            self.stats.acks[int(msg.result)] += 1
            return
        event = self.decoder.feed(msg, receive_s)
        if event is not None and self.on_pose is not None:
            self.on_pose(event)

    def _timesync(self, msg) -> None:
        now_ns = time.monotonic_ns()
        if msg.tc1 == 0:  # the autopilot asks us
            self.send(mavlink().MAVLink_timesync_message(now_ns, msg.ts1))
        elif msg.ts1 in self._timesync_pending:  # an answer to one of ours (not to a GCS)
            self._timesync_pending.remove(msg.ts1)
            self.timesync.add_round_trip(msg.tc1, msg.ts1, now_ns)

    # -- thread -----------------------------------------------------------------------------------
    def start(self) -> "MavlinkLink":
        self._thread = threading.Thread(target=self._run, name="mavlink", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        failures, last_error = 0, None
        while not self._stop.is_set() and not self.ended:
            try:
                self.poll(0.1)
                failures = 0
            except Exception as e:  # keep going through a malformed packet, a socket hiccup, an unplug
                failures += 1
                msg = f"{type(e).__name__}: {e}"
                if msg != last_error:
                    log.warning("MAVLink link %s: %s", self.conn, msg)
                    last_error = msg
                self._stop.wait(min(2.0, 0.1 * 2 ** min(failures, 5)))
                if failures >= 5:
                    self._reopen()

    def _reopen(self) -> None:
        """Open the connection again (a serial adapter that was unplugged and came back)."""
        c = self.config
        try:
            self.link.close()
        except Exception:
            pass
        try:
            link = open_link(self.conn, LinkConfig(c.system_id, c.component_id, c.baud, c.heartbeat_period_s))
        except Exception as e:  # still gone: the next failure tries again
            log.debug("reopen of %s failed: %s", self.conn, e)
            return
        with self._send_lock:
            self.link = link
            self.heartbeat.link = link
        log.info("MAVLink link %s reopened", self.conn)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        try:
            self.link.close()
        except Exception:
            pass

    def pose_at(self, t_local: float):
        """PoseQuery at ``t_local`` (our clock; a log's clock on replay), mapped to the autopilot's
        clock with the current TIMESYNC estimate: interpolated, never extrapolated."""
        from nbx_edge.mavlink.pose_buffer import NO_POSE, PoseQuery

        t = self.timesync.to_remote(t_local)
        return PoseQuery(NO_POSE) if t is None else self.buffer.query(t)

    @property
    def latest_pose_stamp(self) -> float | None:
        """Our-clock time of the newest complete pose (None before one)."""
        t = self.buffer.latest_stamp
        return None if t is None else self.timesync.to_local(t)

    def pose_age_s(self, now: float | None = None) -> float | None:
        t = self.latest_pose_stamp
        return None if t is None else (time.monotonic() if now is None else now) - t
