"""Calibration / evaluation crops for the export (numpy only): depth frames -> world points -> crops.

A crop is one 1 m voxel of the runtime's global lattice (origin 0) with its 1.2 m input volume and
the frame's points inside it (bounds inclusive); a voxel is used when it holds more than 5% of the
frame's sampled points, as in the runtime. All coordinates are the y-up network frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nbx_edge.config import REDWOOD_T_NET_WORLD

REDWOOD_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "redwood_apartment_13k"
# Redwood camera-to-world poses -> y-up network frame (golden/README.md, define_align_matrix).
REDWOOD_ALIGN = np.array(REDWOOD_T_NET_WORLD, dtype=np.float64)
PRIMESENSE = (525.0, 525.0, 319.5, 239.5)


@dataclass
class FrameCrops:
    """All crops one frame updates, batched as the runtime's encoder takes them."""
    points: np.ndarray       # [N,3] float32 world points, each repeated for every crop it feeds
    crop_index: np.ndarray   # [N] int64 in 0..B-1
    crop_lo: np.ndarray      # [B,3] float32 input-volume lower corners
    crop_hi: np.ndarray      # [B,3] float32
    voxel_lo: np.ndarray     # [B,3] float32 query-volume (voxel) lower corners


def depth_to_world(depth_mm: np.ndarray, T_world_cam: np.ndarray, sample: float, rng: np.random.Generator,
                   intrinsics=PRIMESENSE, trunc_m: float = 3.0) -> np.ndarray:
    """uint16 mm depth [H,W] -> a `sample` fraction of its valid points in world, [M,3] float32."""
    fx, fy, cx, cy = intrinsics
    z = depth_mm.astype(np.float32) / np.float32(1000.0)
    v, u = np.nonzero((z > 0) & (z < trunc_m))
    z = z[v, u].astype(np.float64)
    pts = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)
    pts = pts[rng.permutation(len(pts))[: int(len(pts) * sample)]].astype(np.float32)
    T = T_world_cam.astype(np.float32)
    return (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def crops_of_frame(points: np.ndarray, voxel_size_m: float = 1.0, input_size_m: float = 1.2,
                   threshold: float = 0.05, max_crops: int | None = None) -> FrameCrops | None:
    """Bin a frame's world points [N,3] into the input volumes of the lattice voxels they feed
    (voxels with more than `threshold` of the points, ascending key order, at most `max_crops`)."""
    pad = (input_size_m - voxel_size_m) / 2
    pts = points.astype(np.float32)
    offsets = np.array(np.meshgrid([-pad, pad], [-pad, pad], [-pad, pad], indexing="ij")).reshape(3, -1).T
    cand = np.unique(np.concatenate([np.floor((pts + o) / voxel_size_m).astype(np.int64) for o in offsets]),
                     axis=0)
    sel_pts, sel_idx, los, his, vlos = [], [], [], [], []
    for key in cand:
        lo = (key * voxel_size_m - pad).astype(np.float32)
        hi = (key * voxel_size_m + voxel_size_m + pad).astype(np.float32)
        inside = np.all((pts >= lo) & (pts <= hi), axis=1)
        if inside.sum() > threshold * len(pts):
            sel_idx.append(np.full(int(inside.sum()), len(los), np.int64))
            sel_pts.append(pts[inside])
            los.append(lo), his.append(hi), vlos.append((key * voxel_size_m).astype(np.float32))
            if max_crops is not None and len(los) == max_crops:
                break
    if not los:
        return None
    return FrameCrops(np.concatenate(sel_pts), np.concatenate(sel_idx), np.stack(los), np.stack(his),
                      np.stack(vlos))


def redwood_frames(folder: Path, frame_ids, sample: float = 0.05, align: np.ndarray = REDWOOD_ALIGN,
                   seed: int = 0):
    """Yield (frame_id, world points [M,3] float32) of Redwood-layout frames
    (`frame-XXXXXX.depth.png` uint16 mm + `frame-XXXXXX.pose.txt` camera-to-world)."""
    from skimage.io import imread

    rng = np.random.default_rng(seed)
    folder = Path(folder)
    for fid in frame_ids:
        png, pose = folder / f"frame-{fid:06d}.depth.png", folder / f"frame-{fid:06d}.pose.txt"
        if not png.is_file() or not pose.is_file():
            raise FileNotFoundError(f"calibration frame {fid} missing in {folder} ({png.name} / {pose.name})")
        depth = imread(png)
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise ValueError(f"{png}: expected a 16-bit single-channel depth PNG, got {depth.dtype} {depth.shape}")
        T = align.astype(np.float32) @ np.loadtxt(pose).astype(np.float32)
        yield fid, depth_to_world(depth, T, sample, rng)


def sim_frames(n_frames: int, seed: int = 0, kind: str = "apartment", sample: float = 0.05):
    """Yield (frame index, world points [M,3] float32, network frame) of the project's simulator
    (nbx_edge.sim): a procedural furnished scene seen by the simulated PrimeSense camera along a
    MAV flight, n_frames spread over the flight."""
    from nbx_edge.frames import network_from_map
    from nbx_edge.sim import DepthCamera, make_flight, make_scene

    scene = make_scene(seed=seed, kind=kind)
    flight = make_flight(scene, seed=seed, duration_s=max(10.0, n_frames / 2))
    cam = DepthCamera(seed=seed)
    K = cam.intrinsics
    T_net_enu = network_from_map("enu")
    rng = np.random.default_rng(seed)
    for i in np.linspace(0, len(flight.T_world_cam) - 1, n_frames).round().astype(int):
        depth = cam.render(scene, flight.T_world_cam[i])
        yield int(i), depth_to_world(depth, T_net_enu @ flight.T_world_cam[i], sample, rng,
                                     intrinsics=(K.fx, K.fy, K.cx, K.cy))


def frame_ids_in(folder: Path) -> list[int]:
    return sorted(int(p.name[6:12]) for p in Path(folder).glob("frame-*.depth.png"))


def synthetic_frames(n_frames: int, seed: int = 0, n_points: int = 6000):
    """Yield (i, world points [M,3]) of a synthetic 6 x 2.6 x 5 m box room with a few boxes, as seen
    from random viewpoints (surface points within 3 m, every surface sampled uniformly).
    Used where no depth frames are at hand (tests with random weights)."""
    rng = np.random.default_rng(seed)
    room_hi = np.array([6.0, 2.6, 5.0])
    boxes = [(np.array([1.0, 0.0, 1.0]), np.array([1.8, 0.9, 1.6])),
             (np.array([3.5, 0.0, 3.0]), np.array([4.1, 1.8, 3.4])),
             (np.array([4.8, 0.7, 0.5]), np.array([5.6, 0.8, 1.5]))]
    faces = []   # (axis, value, lo2, hi2) rectangles
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for val in (0.0, room_hi[axis]):
            faces.append((axis, val, np.zeros(2), room_hi[others]))
        for lo, hi in boxes:
            for val in (lo[axis], hi[axis]):
                faces.append((axis, val, lo[others], hi[others]))
    areas = np.array([np.prod(f[3] - f[2]) for f in faces])
    for i in range(n_frames):
        cam = rng.uniform([0.5, 1.0, 0.5], room_hi - [0.5, 1.0, 0.5])
        pts = []
        while sum(len(p) for p in pts) < n_points:
            k = rng.choice(len(faces), size=4 * n_points, p=areas / areas.sum())
            uv = rng.uniform(0, 1, (len(k), 2))
            p = np.empty((len(k), 3))
            for j, (axis, val, lo2, hi2) in enumerate(faces):
                m = k == j
                others = [a for a in range(3) if a != axis]
                p[m, axis] = val
                p[np.ix_(m, others)] = lo2 + uv[m] * (hi2 - lo2)
            p = p[np.linalg.norm(p - cam, axis=1) < 3.0]
            pts.append(p + rng.normal(0, 0.005, p.shape))
        yield i, np.concatenate(pts)[:n_points].astype(np.float32)
