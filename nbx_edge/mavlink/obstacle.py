"""OBSTACLE_DISTANCE from the map: 72 horizontal sectors around the vehicle, for PX4 Collision
Prevention and ArduPilot proximity (PRX1_TYPE=2 "MAV") / BendyRuler.

Sector i points ``angle_offset_deg + i * increment_deg`` clockwise from the vehicle's nose
(MAV_FRAME_BODY_FRD; rays are levelled: only the vehicle's yaw turns them). Each sector marches
rays at several heights of a vertical band around the vehicle, from ``min_distance_m`` to
``max_distance_m`` in ``step_m`` steps, through the map's tri-state occupancy:
- an occupied point before any unknown one on some ray: the nearest such distance (cm);
- otherwise a ray that runs into unknown space: UINT16_MAX ("no data"), or, with
  ``unknown_is_obstacle``, the distance where the unknown begins;
- every ray known free to max range: ``max_distance + 1`` ("nothing there").
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

UINT16_MAX = 65535


@dataclass
class ObstacleConfig:
    enabled: bool = True
    rate_hz: float = 12.0  # PX4 wants >= 10 Hz (data older than 0.5 s is dropped); margin for jitter
    sectors: int = 72
    increment_deg: float = 5.0
    angle_offset_deg: float = 0.0
    min_distance_m: float = 0.2
    max_distance_m: float = 8.0
    step_m: float = 0.1
    band_offsets_m: list = field(default_factory=lambda: [-0.3, 0.0, 0.3])  # heights, up positive
    unknown_is_obstacle: bool = False
    max_pose_age_s: float = 0.5  # send nothing while the newest pose is older (link lost): the autopilot times out

    def __post_init__(self):
        if not 1 <= self.sectors <= 72:
            raise ValueError(f"obstacle sectors must be in [1, 72], got {self.sectors}")
        if self.increment_deg <= 0 or self.sectors * self.increment_deg > 360.0 + 1e-6:
            raise ValueError("obstacle increment_deg must be positive with sectors * increment_deg <= 360")
        if not 0 < self.min_distance_m < self.max_distance_m <= 655.0:
            raise ValueError("need 0 < min_distance_m < max_distance_m <= 655 m")
        if self.step_m <= 0 or self.rate_hz <= 0:
            raise ValueError("obstacle step_m and rate_hz must be positive")


def ray_grid(T_ned_frd: np.ndarray, config: ObstacleConfig) -> tuple[np.ndarray, np.ndarray]:
    """Sample points [S, H, K, 3] (NED) for sectors S, band heights H, steps K; and the steps [K] (m)."""
    yaw = math.atan2(T_ned_frd[1, 0], T_ned_frd[0, 0])
    ang = np.deg2rad(config.angle_offset_deg + config.increment_deg * np.arange(config.sectors)) + yaw
    dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)  # [S,3] NED, clockwise = +yaw
    n = int(math.floor((config.max_distance_m - config.min_distance_m) / config.step_m + 1e-9)) + 1
    steps = config.min_distance_m + config.step_m * np.arange(n)
    origin = T_ned_frd[:3, 3]
    heights = np.zeros((len(config.band_offsets_m), 3))
    heights[:, 2] = -np.asarray(config.band_offsets_m, dtype=np.float64)  # up is -z in NED
    pts = origin + heights[None, :, None, :] + dirs[:, None, None, :] * steps[None, None, :, None]
    return pts, steps


def sector_distances_cm(occupied: np.ndarray, unknown: np.ndarray, steps: np.ndarray, config: ObstacleConfig) -> np.ndarray:
    """uint16 [S] distances (cm) from per-sample flags [S, H, K] (see module docstring)."""
    S, H, K = occupied.shape
    idx = np.arange(K)
    first_occ = np.where(occupied, idx, K).min(axis=2)  # [S,H]
    first_unk = np.where(unknown, idx, K).min(axis=2)
    hit = first_occ < np.minimum(first_unk, K)  # occupied seen before any unknown
    blind = (first_unk < K) & ~hit
    max_cm = int(round(config.max_distance_m * 100))
    min_cm = int(round(config.min_distance_m * 100))
    out = np.full(S, max_cm + 1, dtype=np.int64)
    d_hit = np.where(hit, np.round(steps[np.minimum(first_occ, K - 1)] * 100), np.inf).min(axis=1)
    any_hit = np.isfinite(d_hit)
    any_blind = blind.any(axis=1)
    if config.unknown_is_obstacle:
        d_unk = np.where(blind, np.round(steps[np.minimum(first_unk, K - 1)] * 100), np.inf).min(axis=1)
        d = np.minimum(d_hit, d_unk)
        out[np.isfinite(d)] = d[np.isfinite(d)]
    else:
        out[any_blind] = UINT16_MAX
        out[any_hit] = d_hit[any_hit]
    keep = out <= max_cm
    out[keep] = np.clip(out[keep], min_cm, max_cm)
    return out.astype(np.uint16)


def obstacle_distances(occupancy_fn, T_ned_frd: np.ndarray, config: ObstacleConfig, T_map_ned: np.ndarray | None = None) -> np.ndarray:
    """uint16 [sectors] cm. ``occupancy_fn(points_map [N,3]) -> (occupied [N], unknown [N])``."""
    pts, steps = ray_grid(T_ned_frd, config)
    flat = pts.reshape(-1, 3)
    if T_map_ned is not None:
        flat = flat @ T_map_ned[:3, :3].T + T_map_ned[:3, 3]
    occ, unk = occupancy_fn(flat)
    shape = pts.shape[:3]
    return sector_distances_cm(np.asarray(occ, bool).reshape(shape), np.asarray(unk, bool).reshape(shape), steps, config)


def obstacle_distance_message(distances_cm: np.ndarray, config: ObstacleConfig, time_usec: int):
    """pymavlink OBSTACLE_DISTANCE (72 entries; sectors beyond ``config.sectors`` are UINT16_MAX)."""
    from nbx_edge.mavlink.connection import mavlink

    ml = mavlink()
    d = np.full(72, UINT16_MAX, dtype=np.int64)
    d[: len(distances_cm)] = distances_cm
    return ml.MAVLink_obstacle_distance_message(
        int(time_usec) & 0xFFFFFFFFFFFFFFFF,
        ml.MAV_DISTANCE_SENSOR_UNKNOWN,
        [int(v) for v in d],
        0,  # increment (uint8 degrees) unused: increment_f rules
        int(round(config.min_distance_m * 100)),
        int(round(config.max_distance_m * 100)),
        float(config.increment_deg),
        float(config.angle_offset_deg),
        ml.MAV_FRAME_BODY_FRD,
    )


class ObstaclePublisher:
    """Thread sending OBSTACLE_DISTANCE at ``config.rate_hz`` from the newest pose and the map."""

    def __init__(self, link, occupancy_fn, config: ObstacleConfig, T_map_ned: np.ndarray | None = None):
        self.link, self.occupancy_fn, self.config, self.T_map_ned = link, occupancy_fn, config, T_map_ned
        self.sent = 0
        self.skipped_stale = 0
        self.compute_s = 0.0
        self.last_distances: np.ndarray | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def publish_once(self) -> bool:
        t = self.link.buffer.latest_stamp  # the autopilot's clock
        age = self.link.pose_age_s()
        if t is None or age is None or age > self.config.max_pose_age_s:
            self.skipped_stale += 1
            return False
        q = self.link.buffer.query(t)
        if not q.ok:
            return False
        t0 = time.perf_counter()
        d = obstacle_distances(self.occupancy_fn, q.T_ned_frd, self.config, self.T_map_ned)
        self.compute_s = time.perf_counter() - t0
        now = time.monotonic()
        remote = self.link.timesync.to_remote(now)
        self.link.send(obstacle_distance_message(d, self.config, int((remote if remote is not None else now) * 1e6)))
        self.last_distances = d
        self.sent += 1
        return True

    def start(self) -> "ObstaclePublisher":
        self._thread = threading.Thread(target=self._run, name="obstacle-distance", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            try:
                self.publish_once()
            except Exception:  # a failing map query must not kill the output
                import logging

                logging.getLogger(__name__).exception("OBSTACLE_DISTANCE computation failed")
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:  # fell behind: do not burst
                nxt = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
