"""Shared parts of the fault-injection tests: a MAVLink injector (pymavlink over loopback UDP),
small depth frames, a FIFO depth writer, and an Edge on the bundled models."""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from nbx_edge.intrinsics import Intrinsics
from nbx_edge.mavlink.link import MavlinkConfig

SMALL = Intrinsics(64, 48, 52.5, 52.5, 31.5, 23.5)  # a 1/10 PrimeSense: cheap frames


def small_depth(seed: int = 0, mm: int = 1500, patch: bool = False) -> np.ndarray:
    """uint16 [48,64] mm: a wall at ~1.5 m with a little noise and a few dropouts (patch: only a
    16x12 pixel patch in the middle returns, a cheap frame)."""
    rng = np.random.default_rng(seed)
    d = (mm + rng.normal(0, 5, (SMALL.height, SMALL.width))).astype(np.uint16)
    d[rng.random(d.shape) < 0.02] = 0
    if patch:
        keep = np.zeros(d.shape, bool)
        keep[18:30, 24:40] = True
        d[~keep] = 0
    return d


def make_edge(**kw):
    """Edge on the bundled models (real onnxruntime), one ORT thread: this machine is shared."""
    from nbx_edge import Edge, EdgeConfig

    return Edge(EdgeConfig(inference_threads=1, **kw))


class Injector:
    """Sends MAVLink 2 from a fake autopilot (or an attacker) to ``port`` on 127.0.0.1."""

    def __init__(self, port: int, system_id: int = 1):
        from nbx_edge.mavlink.connection import mavutil

        self.mu = mavutil()
        self.ml = self.mu.mavlink
        self.conn = self.mu.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system_id,
                                               source_component=1, dialect="common")
        self.system_id = system_id
        self.sent = 0

    def _send(self, msg, system_id=None, component_id=1) -> bytes:
        mav = self.conn.mav
        old = mav.srcSystem, mav.srcComponent
        mav.srcSystem, mav.srcComponent = system_id or self.system_id, component_id
        try:
            buf = msg.pack(mav)
        finally:
            mav.srcSystem, mav.srcComponent = old
        self.conn.write(buf)
        self.sent += 1
        return buf

    def heartbeat(self, system_id=None, gcs=False):
        ml = self.ml
        if gcs:
            msg = ml.MAVLink_heartbeat_message(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
        else:
            msg = ml.MAVLink_heartbeat_message(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_PX4, 0, 0,
                                               ml.MAV_STATE_ACTIVE, 3)
        return self._send(msg, system_id)

    def odometry_msg(self, t_s: float, p, q=(1.0, 0.0, 0.0, 0.0), reset: int = 0):
        ml = self.ml
        nan = float("nan")
        return ml.MAVLink_odometry_message(int(round(t_s * 1e6)), ml.MAV_FRAME_LOCAL_NED, ml.MAV_FRAME_BODY_FRD,
                                           *map(float, p), list(map(float, q)), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                           [nan] * 21, [nan] * 21, reset)

    def odometry(self, t_s, p, q=(1.0, 0.0, 0.0, 0.0), reset=0, system_id=None) -> bytes:
        return self._send(self.odometry_msg(t_s, p, q, reset), system_id)

    def bad_crc(self, t_s, p, reset=0) -> None:
        """A well-framed ODOMETRY whose checksum is wrong."""
        mav = self.conn.mav
        buf = bytearray(self.odometry_msg(t_s, p, reset=reset).pack(mav))
        buf[-1] ^= 0x5A
        self.conn.write(bytes(buf))
        self.sent += 1

    def garbage(self, rng, n: int | None = None) -> None:
        self.conn.write(rng.bytes(int(n if n is not None else rng.integers(1, 300))))
        self.sent += 1

    def close(self):
        self.conn.close()


class FifoWriter(threading.Thread):
    """Writes raw depth frames into a FIFO on a schedule: items are (nominal local time, bytes) or
    ("close", seconds) (the writer vanishes for that long, then reopens) or ("stall", seconds,
    bytes) (writes the first half, stalls, then the rest)."""

    def __init__(self, path, items):
        super().__init__(daemon=True)
        self.path, self.items = str(path), items
        self.error: Exception | None = None
        self.written = 0

    def run(self):
        try:
            fd = os.open(self.path, os.O_WRONLY)
            for it in self.items:
                if it[0] == "close":
                    os.close(fd)
                    time.sleep(it[1])
                    fd = os.open(self.path, os.O_WRONLY)
                    continue
                if it[0] == "stall":
                    half = len(it[2]) // 2
                    _write_all(fd, it[2][:half])
                    time.sleep(it[1])
                    _write_all(fd, it[2][half:])
                    self.written += 1
                    continue
                t, data = it
                wait = t - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                _write_all(fd, data)
                self.written += 1
            os.close(fd)
        except Exception as e:  # reported by the test
            self.error = e


def _write_all(fd, data: bytes) -> None:
    mv = memoryview(data)
    while mv:
        n = os.write(fd, mv)
        mv = mv[n:]


def run_with_injector(tmp_path, edge, schedule_poses, frame_times, duration_s, depth_items=None,
                       run_kw=None):
    """Runner on a FIFO + udpin link; schedule_poses(inj, t0) runs in a thread (sends poses);
    returns (summary, runner, t0)."""
    from nbx_edge.depth.rawstream import pack_frame
    from nbx_edge.run import CameraConfig, LoopConfig, RunConfig, RunOptions, Runner

    fifo = tmp_path / "depth.fifo"
    os.mkfifo(fifo)
    state = {}

    def on_ready(runner):
        t0 = time.monotonic() + 0.3
        state["t0"] = t0
        inj = Injector(runner.link.link.port.getsockname()[1])
        state["inj"] = inj
        th = threading.Thread(target=schedule_poses, args=(inj, t0), daemon=True)
        th.start()
        state["thread"] = th
        items = depth_items(t0) if depth_items else [
            (t0 + ft, pack_frame(small_depth(i, 1000, patch=True), int((t0 + ft) * 1e9), 0.001, SMALL, i))
            for i, ft in enumerate(frame_times)]
        w = FifoWriter(fifo, items)
        w.start()
        state["writer"] = w

    cfg = RunConfig(camera=CameraConfig(intrinsics=SMALL.as_dict()), mavlink=MavlinkConfig(request_streams=False),
                    run=LoopConfig(pose_wait_s=0.5, max_pending_frames=16, **(run_kw or {})))
    opt = RunOptions(depth=f"fifo:{fifo}", mavlink="udpin:127.0.0.1:0", edge=edge, status=False,
                     obstacle=False, duration_s=duration_s, on_ready=on_ready)
    runner = Runner(cfg, opt)
    summary = runner.run()
    state["thread"].join(10)
    state["writer"].join(10)
    state["inj"].close()
    assert state["writer"].error is None, state["writer"].error
    return summary, runner, state["t0"]


def sleep_until(t):
    w = t - time.monotonic()
    if w > 0:
        time.sleep(w)


def read_frames(src, n: int, timeout_s: float = 10.0) -> list:
    """Up to n frames read from an open depth source within timeout_s (0.1 s per read)."""
    got, end = [], time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < end:
        f = src.read(0.1)
        if f is not None:
            got.append(f)
    return got
