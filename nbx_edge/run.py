"""The driver loop behind ``nbx-edge run``: depth frames + MAVLink poses -> Edge.

Wiring only (each part is its own object): a depth source (reopened with backoff when it
vanishes), a :class:`~nbx_edge.mavlink.link.MavlinkLink` filling the pose buffer in a thread,
the map (:class:`~nbx_edge.edge.Edge`), an OBSTACLE_DISTANCE publisher thread, and the optional
query service for planners in other processes. Each depth frame is posed at its capture time
(interpolated, never extrapolated; frames whose pose is missing, stale or straddles a reset
are dropped and counted), transformed body FRD -> camera with the configured mount, and
integrated. SIGINT / SIGTERM stop the loop; the map is flushed and saved on the way out.

Config file (``--config``, YAML): sections ``edge`` (EdgeConfig keys), ``camera``, ``mavlink``,
``obstacle``, ``run`` (fields of the dataclasses below); a file of bare EdgeConfig keys (the
output of ``nbx-edge dump-config``) is accepted too.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import signal
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nbx_edge.config import ConfigError, EdgeConfig
from nbx_edge.frames import R_BODY_CAM_FORWARD, R_ENU_NED, make_transform, rigid_transform
from nbx_edge.intrinsics import PRESETS, Intrinsics
from nbx_edge.mavlink.link import MavlinkConfig
from nbx_edge.mavlink.obstacle import ObstacleConfig

log = logging.getLogger("nbx_edge.run")

# Body FRD <- camera optical for a camera looking down, image top towards the nose.
R_BODY_CAM_DOWN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
MOUNTS = {"forward": R_BODY_CAM_FORWARD, "down": R_BODY_CAM_DOWN}


def _rpy_frd(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    r, p, y = np.deg2rad([roll_deg, pitch_deg, yaw_deg])
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@dataclass
class CameraConfig:
    """Depth camera: intrinsics and mount (extrinsics body FRD <- camera optical)."""

    intrinsics: object = "d435"  # preset name (primesense, d435) or {width, height, fx, fy, cx, cy}
    mount: str = "forward"  # forward | down
    mount_rpy_deg: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # extra FRD rotation; pitch < 0 tilts down
    mount_translation_m: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # camera centre in body FRD
    T_body_cam: list | None = None  # full 4x4 (body FRD <- optical); overrides mount/rpy/translation
    depth_scale_m: float = 0.001  # metres per unit for sources that do not say (V4L2)
    width: int = 0  # V4L2 format request; 0 keeps the driver's
    height: int = 0

    def get_intrinsics(self) -> Intrinsics:
        if isinstance(self.intrinsics, str):
            if self.intrinsics not in PRESETS:
                raise ConfigError(f"camera.intrinsics must be one of {sorted(PRESETS)} or a mapping, got {self.intrinsics!r}")
            return PRESETS[self.intrinsics]
        if isinstance(self.intrinsics, Intrinsics):
            return self.intrinsics
        try:
            return Intrinsics.from_dict(self.intrinsics)
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"camera.intrinsics: {e!r}") from None

    def get_T_body_cam(self) -> np.ndarray:
        """[4,4] body FRD <- camera optical."""
        if self.T_body_cam is not None:
            try:
                return rigid_transform(self.T_body_cam, "camera.T_body_cam")
            except ValueError as e:
                raise ConfigError(str(e)) from None
        if self.mount not in MOUNTS:
            raise ConfigError(f"camera.mount must be one of {sorted(MOUNTS)}, got {self.mount!r}")
        if len(self.mount_rpy_deg) != 3 or len(self.mount_translation_m) != 3:
            raise ConfigError("camera.mount_rpy_deg and camera.mount_translation_m need 3 numbers each")
        return make_transform(_rpy_frd(*self.mount_rpy_deg) @ MOUNTS[self.mount], self.mount_translation_m)


@dataclass
class LoopConfig:
    pose_wait_s: float = 0.5  # how long a frame may wait for the pose after its stamp
    max_pending_frames: int = 4
    replay_rate_hz: float = 0.0  # folder replay: 0 = as fast as frames are integrated
    status_period_s: float = 0.5


ZERO_ALLOWED = {"system_id", "replay_rate_hz", "pose_wait_s", "width", "height", "angle_offset_deg"}


def _check_numbers(section: str, obj) -> None:
    """Numeric fields (defaults int/float) must be finite numbers; rates, times, counts > 0
    (>= 0 for ZERO_ALLOWED); ConfigError naming section.key otherwise."""
    for f in dataclasses.fields(obj):
        if isinstance(f.default, bool) or not isinstance(f.default, (int, float)):
            continue
        v = getattr(obj, f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{section}.{f.name} must be a finite number, got {v!r}")
        if f.name == "angle_offset_deg":
            continue
        if v < 0 or (v == 0 and f.name not in ZERO_ALLOWED):
            raise ConfigError(f"{section}.{f.name} must be {'>= 0' if f.name in ZERO_ALLOWED else '> 0'}, got {v!r}")


@dataclass
class RunConfig:
    edge: EdgeConfig = field(default_factory=EdgeConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    obstacle: ObstacleConfig = field(default_factory=ObstacleConfig)
    run: LoopConfig = field(default_factory=LoopConfig)

    SECTIONS = ("edge", "camera", "mavlink", "obstacle", "run")

    @classmethod
    def from_dict(cls, d: dict | None) -> "RunConfig":
        d = dict(d or {})
        if d and not set(d) & set(cls.SECTIONS):
            return cls(edge=EdgeConfig.from_dict(d))  # a bare EdgeConfig file
        unknown = sorted(set(d) - set(cls.SECTIONS))
        if unknown:
            raise ConfigError(f"unknown config section(s) {unknown}; sections: {list(cls.SECTIONS)}")
        kw = {"edge": EdgeConfig.from_dict(d.get("edge"))}
        for name, typ in (("camera", CameraConfig), ("mavlink", MavlinkConfig), ("obstacle", ObstacleConfig), ("run", LoopConfig)):
            sect = d.get(name) or {}
            if not isinstance(sect, dict):
                raise ConfigError(f"config section {name!r} must be a mapping")
            known = {f.name for f in dataclasses.fields(typ)}
            bad = sorted(set(sect) - known)
            if bad:
                raise ConfigError(f"unknown key(s) {bad} in section {name!r}; known: {sorted(known)}")
            try:
                kw[name] = typ(**sect)
            except (TypeError, ValueError) as e:
                raise ConfigError(f"section {name!r}: {e}") from None
            _check_numbers(name, kw[name])
        return cls(**kw)

    @classmethod
    def from_yaml(cls, path) -> "RunConfig":
        import yaml

        try:
            d = yaml.safe_load(Path(path).read_text())
        except OSError as e:
            raise ConfigError(f"cannot read config {path}: {e.strerror}") from None
        except yaml.YAMLError as e:
            raise ConfigError(f"config {path} is not valid YAML: {e}") from None
        if d is not None and not isinstance(d, dict):
            raise ConfigError(f"config {path} must be a mapping of sections")
        return cls.from_dict(d)


@dataclass
class RunOptions:
    depth: str
    mavlink: str | None = None
    models: str | None = None
    load: str | None = None
    save: str | None = None  # None: no save
    serve: str | None = None
    max_frames: int = 0  # 0: unlimited
    duration_s: float = 0.0  # 0: unlimited
    rerun: str | None = None
    status: bool = True
    obstacle: bool = True
    edge: object | None = None  # an already built Edge to map into (instead of models/load)
    on_ready: object | None = None  # callback(runner) once the link, source and map are up


class Runner:
    """One ``nbx-edge run`` session; :meth:`run` returns a summary dict (and keeps ``self.edge``)."""

    def __init__(self, config: RunConfig, options: RunOptions):
        self.cfg, self.opt = config, options
        self.stop_event = threading.Event()
        self.dropped: Counter = Counter()
        self.frames_received = 0
        self.frames_integrated = 0
        self.integrate_s: list[float] = []
        self.frame_age_s: list[float] = []
        self.poses_used: list[tuple[int, float, np.ndarray]] = []  # (sequence, stamp_s, T_map_cam)
        self._recent: deque[float] = deque(maxlen=20)
        self._errors_logged: set[str] = set()
        self.edge = None
        self.link = None
        self.publisher = None
        self.service = None
        self.viz = None
        self._status_tty = sys.stderr.isatty()
        self._last_status = 0.0
        self._started = 0.0

    # -- setup -----------------------------------------------------------------------------------
    def _T_map_ned(self) -> np.ndarray:
        return np.eye(4) if self.cfg.edge.map_frame == "ned" else make_transform(R_ENU_NED)

    def _open(self) -> None:
        from nbx_edge.depth import ReopeningSource, get_source
        from nbx_edge.edge import OCCUPIED, UNKNOWN, Edge

        cfg, opt = self.cfg, self.opt
        self.intrinsics = cfg.camera.get_intrinsics()
        self.T_body_cam = cfg.camera.get_T_body_cam()
        t0 = time.perf_counter()
        if opt.edge is not None:
            self.edge = opt.edge
        else:
            log.info("loading the models and compiling the kernels (the first start after an install "
                     "compiles for about 35 s on 2 cores; later starts load numba's cache)")
            if opt.load:
                log.info("resuming map %s", opt.load)
                self.edge = Edge.load(opt.load, models=opt.models)
            else:
                self.edge = Edge(cfg.edge, models=opt.models)
            log.info("map ready in %.1f s", time.perf_counter() - t0)
        self.source = ReopeningSource(get_source(opt.depth, width=cfg.camera.width, height=cfg.camera.height,
                                                 depth_scale_m=cfg.camera.depth_scale_m,
                                                 replay_rate_hz=cfg.run.replay_rate_hz))
        if opt.mavlink:
            from nbx_edge.mavlink.link import MavlinkLink

            self.link = MavlinkLink(opt.mavlink, cfg.mavlink).start()
            if opt.obstacle and cfg.obstacle.enabled and not self.link.replay:
                from nbx_edge.mavlink.obstacle import ObstaclePublisher

                edge = self.edge

                def occupancy(points):
                    _, state = edge.occupancy(points)
                    return state == OCCUPIED, state == UNKNOWN

                self.publisher = ObstaclePublisher(self.link, occupancy, cfg.obstacle, self._T_map_ned()).start()
        if opt.serve:
            from nbx_edge.service import QueryService

            self.service = QueryService(self.edge, opt.serve).start()
            log.info("query service on %s", self.service.address)
        if opt.rerun:
            from nbx_edge.viz import RerunLogger

            self.viz = RerunLogger(opt.rerun, self.cfg.edge.map_frame)
            if self.service is not None:
                self.service.observer = self.viz.log_queries

    # -- per frame -------------------------------------------------------------------------------
    def _pose(self, frame, now: float):
        """(T_map_cam, None) | (None, drop_reason) | (None, "wait")."""
        if self.link is None:
            if frame.T_map_cam is None:
                raise ValueError(f"depth source {self.opt.depth!r} carries no poses: give --mavlink")
            return frame.T_map_cam, None
        from nbx_edge.mavlink import pose_buffer as pb

        q = self.link.pose_at(frame.stamp_s)
        if q.ok:
            return self._T_map_ned() @ q.T_ned_frd @ self.T_body_cam, None
        if q.reason in (pb.NOT_YET, pb.NO_POSE) and now - frame.stamp_s < self.cfg.run.pose_wait_s and not self.link.ended:
            return None, "wait"
        return None, {pb.NOT_YET: "no_pose_after_frame", pb.NO_POSE: "no_pose"}.get(q.reason, q.reason)

    def _integrate(self, frame, T_map_cam) -> None:
        intr = frame.intrinsics or self.intrinsics
        depth = frame.depth
        if depth.shape != (intr.height, intr.width):
            self._drop("size_mismatch", f"frame is {depth.shape[1]}x{depth.shape[0]}, intrinsics say {intr.width}x{intr.height}")
            return
        if abs(frame.depth_scale_m * self.edge.config.depth_units_per_m - 1.0) > 1e-6:
            depth = depth.astype(np.float32) * np.float32(frame.depth_scale_m)
        t0 = time.perf_counter()
        try:
            self.edge.integrate(depth, T_map_cam, intr, stamp=frame.stamp_s)
        except ValueError as e:  # refused by the map (e.g. a diverged pose far outside the lattice): unchanged
            self._drop("bad_frame", str(e))
            return
        dt = time.perf_counter() - t0
        self.integrate_s.append(dt)
        self.frame_age_s.append(time.monotonic() - frame.stamp_s)
        self.frames_integrated += 1
        if self.frames_integrated == 1:
            log.info("first frame integrated (%.0f ms, %s poses)", 1e3 * dt, "MAVLink" if self.link else "dataset")
        self.poses_used.append((frame.sequence, frame.stamp_s, T_map_cam))
        self._recent.append(time.monotonic())
        if self.viz is not None:
            self.viz.log_frame(self.frames_integrated, frame, T_map_cam, intr, self.edge)

    def _drop(self, reason: str, detail: str | None = None) -> None:
        self.dropped[reason] += 1
        if detail and reason not in self._errors_logged:
            self._errors_logged.add(reason)
            log.error("dropping frames: %s", detail)

    # -- status ----------------------------------------------------------------------------------
    def status(self) -> dict:
        now = time.monotonic()
        rec = [t for t in self._recent if now - t < 5.0]
        fps = (len(rec) - 1) / (rec[-1] - rec[0]) if len(rec) > 1 and rec[-1] > rec[0] else 0.0
        st = self.edge.stats() if self.edge is not None else {}
        q_ms = None
        if self.service is not None and self.service.requests:
            q_ms = 1e3 * self.service.latency_s
        elif self.publisher is not None and self.publisher.sent:
            q_ms = 1e3 * self.publisher.compute_s
        return {
            "fps": fps,
            "pose_age_s": self.link.pose_age_s(now) if self.link else None,
            "frames": self.frames_integrated,
            "received": self.frames_received,
            "dropped": sum(self.dropped.values()),
            "voxels": st.get("voxels_allocated", 0),
            "voxels_encoded": st.get("voxels_encoded", 0),
            "query_ms": q_ms,
            "source": self.source.state,
        }

    def _print_status(self, force: bool = False) -> None:
        if not self.opt.status:
            return
        now = time.monotonic()
        period = self.cfg.run.status_period_s if self._status_tty else 5.0
        if not force and now - self._last_status < period:
            return
        self._last_status = now
        s = self.status()
        age = "-" if s["pose_age_s"] is None else f"{1e3 * s['pose_age_s']:.0f}ms"
        q = "-" if s["query_ms"] is None else f"{s['query_ms']:.1f}ms"
        line = (f"{s['fps']:4.1f} fps | frames {s['frames']} (dropped {s['dropped']}) | pose age {age} | "
                f"voxels {s['voxels']} ({s['voxels_encoded']} encoded) | query {q} | depth {s['source']}")
        if self._status_tty:
            sys.stderr.write("\r\x1b[2K" + line)
            sys.stderr.flush()
        else:
            log.info(line)

    # -- loop ------------------------------------------------------------------------------------
    def _install_signals(self):
        if threading.current_thread() is not threading.main_thread():
            return {}
        old = {}

        def handler(signum, _frame):
            log.info("%s: stopping, saving the map", signal.Signals(signum).name)
            self.stop_event.set()
            signal.signal(signum, old.get(signum, signal.SIG_DFL))  # a second signal kills

        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.getsignal(s)
            signal.signal(s, handler)
        return old

    def run(self) -> dict:
        from nbx_edge.depth import EndOfStream

        old = self._install_signals()
        try:
            self._open()
            if self.opt.on_ready is not None:
                self.opt.on_ready(self)
            self._started = time.monotonic()
            pending: deque = deque()
            end_of_stream = False
            while not self.stop_event.is_set():
                now = time.monotonic()
                if self.opt.max_frames and self.frames_integrated >= self.opt.max_frames:
                    break
                if self.opt.duration_s and now - self._started >= self.opt.duration_s:
                    break
                if not end_of_stream:
                    try:
                        frame = self.source.read(0.01 if pending else 0.1)
                    except EndOfStream:
                        end_of_stream = True
                        frame = None
                    if frame is not None:
                        self.frames_received += 1
                        pending.append(frame)
                        while len(pending) > self.cfg.run.max_pending_frames:
                            pending.popleft()
                            self._drop("pose_wait_overflow")
                while pending and not self.stop_event.is_set():
                    T, reason = self._pose(pending[0], time.monotonic())
                    if reason == "wait":
                        break
                    frame = pending.popleft()
                    if T is None:
                        self._drop(reason)
                    else:
                        self._integrate(frame, T)
                    if self.opt.max_frames and self.frames_integrated >= self.opt.max_frames:
                        break
                if end_of_stream and not pending:
                    break
                self._print_status()
            return self._finish()
        finally:
            self._close()
            for s, h in old.items():
                signal.signal(s, h)

    def _finish(self) -> dict:
        self._print_status(force=True)
        if self.opt.status and self._status_tty:
            sys.stderr.write("\n")
        if self.publisher is not None:
            self.publisher.stop()
        self.edge.flush()
        if self.opt.save:
            Path(self.opt.save).parent.mkdir(parents=True, exist_ok=True)
            self.edge.save(self.opt.save)
            log.info("map saved to %s", self.opt.save)
        return self.summary()

    def summary(self) -> dict:
        wall = time.monotonic() - self._started if self._started else 0.0
        st = self.edge.stats() if self.edge is not None else {}
        integ = np.array(self.integrate_s) if self.integrate_s else np.zeros(0)
        out = {
            "frames": self.frames_integrated,
            "frames_received": self.frames_received,
            "frames_dropped": dict(self.dropped),
            "wall_s": wall,
            "frame_rate_hz": self.frames_integrated / wall if wall > 0 else 0.0,
            "integrate_ms_mean": float(1e3 * integ.mean()) if integ.size else None,
            "integrate_ms_p95": float(1e3 * np.percentile(integ, 95)) if integ.size else None,
            "frame_age_ms_mean": float(1e3 * np.mean(self.frame_age_s)) if self.frame_age_s else None,
            "voxels_allocated": st.get("voxels_allocated", 0),
            "voxels_encoded": st.get("voxels_encoded", 0),
            "voxels_decoded": st.get("voxels_decoded", 0),
            "map_bytes": st.get("map_bytes", 0),
            "saved": self.opt.save,
            "depth_source_losses": getattr(self.source, "losses", 0) if hasattr(self, "source") else 0,
            "depth_source_reopens": getattr(self.source, "reopens", 0) if hasattr(self, "source") else 0,
        }
        if self.link is not None:
            d = self.link.decoder
            out["mavlink"] = {
                "vehicle": dataclasses.asdict(d.vehicle) if d.vehicle else None,
                "pose_messages": dict(d.received),
                "pose_rejected": dict(d.rejected),
                "pose_discontinuities": d.discontinuities,
                "stream_requests": dict(self.link.stats.requests),
                "timesync_round_trips": self.link.timesync.round_trips,
                "timesync_rtt_ms": None if self.link.timesync.rtt_s is None else 1e3 * self.link.timesync.rtt_s,
                "heartbeats_sent": self.link.heartbeat.sent,
            }
        if self.publisher is not None:
            out["obstacle_distance"] = {
                "sent": self.publisher.sent,
                "rate_hz": self.publisher.sent / wall if wall > 0 else 0.0,
                "compute_ms_last": 1e3 * self.publisher.compute_s,
            }
        if self.service is not None:
            out["service"] = {"address": self.service.address, "requests": self.service.requests, "errors": self.service.errors}
        return out

    def _close(self) -> None:
        for part in (self.publisher, self.service, self.link):
            if part is not None:
                try:
                    part.stop()
                except Exception:  # closing must not hide the run's own error
                    log.exception("while stopping %s", type(part).__name__)
        if getattr(self, "source", None) is not None:
            self.source.close()
        if self.viz is not None:
            self.viz.close()


def run(config: RunConfig, options: RunOptions) -> tuple[dict, object]:
    """Run until a limit, the end of a replay, or SIGINT/SIGTERM; returns (summary, edge)."""
    runner = Runner(config, options)
    summary = runner.run()
    return summary, runner.edge


def default_save_path() -> str:
    return time.strftime("runs/map-%Y%m%d-%H%M%S.nbx")
