"""Evaluation sequences: depth frames with clean camera poses in a gravity-aligned world frame.

- Redwood (`redwood_sequence`): the real frames of a Redwood-style folder. The world frame is the
  y-up network frame after the alignment matrix A of ../shared/golden/README.md
  (T_world_cam = A @ pose): floor at y ~ 0, up axis 1, horizontal axes x and z.
- Simulator (`sim_sequence`): a held-out procedural apartment and a MAV flight through it
  (nbx_edge.sim), world frame ENU (z up, floor at z = 0), exact ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import islice

import numpy as np

from nbx_edge.config import REDWOOD_T_NET_WORLD
from nbx_edge.frames import network_from_map
from nbx_edge.intrinsics import Intrinsics

# Redwood apartment alignment A (golden README; the runtime's constant).
REDWOOD_ALIGN = np.array(REDWOOD_T_NET_WORLD, dtype=np.float64)


@dataclass
class EvalSequence:
    """Frames of one evaluation run. depth_mm [N] uint16 [H,W]; T_world_cam [N,4,4] clean poses."""

    name: str
    frame_ids: list
    depth_mm: list
    T_world_cam: np.ndarray
    intrinsics: Intrinsics
    up_axis: int                 # world axis that points up (against gravity)
    floor_height_m: float | None  # known floor level along up_axis (None: estimate from the GT)
    T_net_world: np.ndarray      # EdgeConfig.T_net_map for this world frame
    scene: object = field(default=None, repr=False)  # nbx_edge.sim Scene for simulated sequences

    def __len__(self) -> int:
        return len(self.frame_ids)


def redwood_sequence(path, n_frames: int | None = None, align: np.ndarray = REDWOOD_ALIGN,
                     start: int = 0) -> EvalSequence:
    """n_frames frames (all if None) of a Redwood-style folder from frame index start, aligned by `align`."""
    from nbx_edge.dataset import RedwoodFolder

    folder = RedwoodFolder(path)
    if not 0 <= int(start) < len(folder):
        raise ValueError(f"start frame {start} is outside the folder's {len(folder)} frames")
    left = len(folder) - int(start)
    n = left if n_frames is None else min(int(n_frames), left)
    if n <= 0:
        raise ValueError(f"n_frames must be positive, got {n_frames}")
    frames = [folder[i] for i in range(int(start), int(start) + n)]
    return EvalSequence(
        name=f"redwood:{folder.path.name}", frame_ids=[f.frame_id for f in frames],
        depth_mm=[f.depth_mm for f in frames],
        T_world_cam=np.stack([align @ f.T_world_cam for f in frames]),
        intrinsics=folder.intrinsics, up_axis=1, floor_height_m=None, T_net_world=np.eye(4))


def sim_sequence(seed: int, n_frames: int = 300, frame_rate_hz: float = 5.0, kind: str = "apartment") -> EvalSequence:
    """n_frames frames of a simulated flight (seeded scene, flight and sensor noise) at frame_rate_hz."""
    from nbx_edge.sim import DepthCamera, make_flight, make_scene, simulate_frames

    if n_frames <= 0:
        raise ValueError(f"n_frames must be positive, got {n_frames}")
    scene = make_scene(seed, kind=kind)
    # Very short flights have no room to manoeuvre: fly at least 10 s and keep the first n_frames.
    flight = make_flight(scene, seed, duration_s=max(n_frames / frame_rate_hz, 10.0), camera_rate_hz=frame_rate_hz)
    camera = DepthCamera(seed=seed)
    frames = list(islice(simulate_frames(scene, flight, camera), n_frames))
    return EvalSequence(
        name=f"sim:{kind}:{seed}", frame_ids=[f.frame_id for f in frames], depth_mm=[f.depth_mm for f in frames],
        T_world_cam=np.stack([f.T_world_cam for f in frames]), intrinsics=camera.intrinsics, up_axis=2,
        floor_height_m=0.0, T_net_world=network_from_map("enu"), scene=scene)


def camera_points(depth_mm: np.ndarray, intrinsics: Intrinsics, stride: int = 1, depth_max_m: float = 3.0):
    """Camera-frame points [M,3] float64 and ranges of valid pixels (0 < z < depth_max_m) on a pixel stride."""
    z = depth_mm[::stride, ::stride].astype(np.float64) / 1000.0
    v, u = np.mgrid[0:depth_mm.shape[0]:stride, 0:depth_mm.shape[1]:stride]
    ok = (z > 0) & (z < depth_max_m)
    z, u, v = z[ok], u[ok], v[ok]
    return np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], axis=1)


def observed_points(seq: EvalSequence, stride: int = 4, voxel_m: float = 0.02, depth_max_m: float = 3.0) -> np.ndarray:
    """World points [M,3] of all frames with clean poses, one per voxel_m cell (the observed area)."""
    keys = []
    for depth, T in zip(seq.depth_mm, seq.T_world_cam):
        p = camera_points(depth, seq.intrinsics, stride, depth_max_m) @ T[:3, :3].T + T[:3, 3]
        keys.append(np.unique(np.floor(p / voxel_m).astype(np.int64), axis=0))
    cells = np.unique(np.concatenate(keys), axis=0) if keys else np.zeros((0, 3), np.int64)
    return (cells + 0.5) * voxel_m
