"""Redwood-style depth folders: frames of 16-bit depth PNGs (mm) with camera-to-world poses.

Layout (as in the real Redwood data, plus optional extras written by the simulator):

    frame-XXXXXX.depth.png   uint16 [H,W] depth in millimetres, 0 = no return
    frame-XXXXXX.pose.txt    4x4 T_world_cam (camera optical frame -> world), whitespace separated
    intrinsics.json          optional: {"width", "height", "fx", "fy", "cx", "cy"} (else PrimeSense)
    stamps.txt               optional: "frame_id stamp_s" per line
    body_poses.txt           optional: "stamp_s tx ty tz qw qx qy qz" per line (T_world_body)
    gt_mesh.ply              optional: ground-truth triangle mesh, world frame

Frames are sorted by frame id; ids need not be contiguous (the real data steps by 30).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from nbx_edge.frames import rigid_transform
from nbx_edge.intrinsics import PRIMESENSE, Intrinsics

_DEPTH_RE = re.compile(r"^frame-(\d{6})\.depth\.png$")
INTRINSICS_FILE = "intrinsics.json"
STAMPS_FILE = "stamps.txt"
BODY_POSES_FILE = "body_poses.txt"
GT_MESH_FILE = "gt_mesh.ply"


@dataclass
class Frame:
    """One depth frame: depth_mm uint16 [H,W] (0 = no return), T_world_cam [4,4] float64
    (camera optical -> world), stamp_s (seconds) when known."""

    frame_id: int
    depth_mm: np.ndarray
    T_world_cam: np.ndarray
    stamp_s: float | None = None


def depth_path(folder: Path, frame_id: int) -> Path:
    return Path(folder) / f"frame-{frame_id:06d}.depth.png"


def pose_path(folder: Path, frame_id: int) -> Path:
    return Path(folder) / f"frame-{frame_id:06d}.pose.txt"


def read_depth_png(path, intrinsics: Intrinsics | None = None) -> np.ndarray:
    """uint16 [H,W] depth in mm from a 16-bit single-channel PNG; ValueError naming the file."""
    import imageio.v3 as iio

    path = Path(path)
    try:
        img = iio.imread(path, plugin="pillow")
    except Exception as e:  # imageio raises many kinds; keep the file name in front
        raise ValueError(f"{path}: cannot read depth PNG ({e})") from e
    if img.dtype != np.uint16 or img.ndim != 2:
        raise ValueError(f"{path}: depth PNG must be 16-bit single channel, got {img.dtype} {img.shape}")
    if intrinsics is not None and img.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, intrinsics say {intrinsics.width}x{intrinsics.height}")
    return img


def write_depth_png(path, depth_mm: np.ndarray) -> None:
    """Write uint16 [H,W] depth in mm as a 16-bit PNG."""
    import imageio.v3 as iio

    d = np.asarray(depth_mm)
    if d.dtype != np.uint16 or d.ndim != 2:
        raise ValueError(f"{path}: depth must be uint16 [H,W], got {d.dtype} {d.shape}")
    iio.imwrite(Path(path), d, plugin="pillow")


def read_pose(path) -> np.ndarray:
    """T_world_cam [4,4] float64 from a pose text file, re-orthonormalised; ValueError naming the file
    if it is not a finite rigid transform (frames.rigid_transform)."""
    path = Path(path)
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except Exception as e:
        raise ValueError(f"{path}: cannot parse pose ({e})") from e
    if T.shape != (4, 4):
        raise ValueError(f"{path}: pose must be a 4x4 matrix, got shape {T.shape}")
    return rigid_transform(T, f"{path}: pose")


def write_pose(path, T: np.ndarray) -> None:
    """Write a 4x4 transform in the Redwood text format."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{path}: pose must be 4x4, got {T.shape}")
    np.savetxt(Path(path), T, fmt="%.18e")


class RedwoodFolder:
    """Frames of a Redwood-style folder, read lazily: len(), iteration, indexing (by position)."""

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise FileNotFoundError(f"{self.path}: not a directory")
        ids = sorted(int(m.group(1)) for f in self.path.iterdir() if (m := _DEPTH_RE.match(f.name)))
        if not ids:
            raise ValueError(f"{self.path}: no frame-XXXXXX.depth.png files")
        missing = [i for i in ids if not pose_path(self.path, i).exists()]
        if missing:
            raise ValueError(f"{pose_path(self.path, missing[0])}: missing pose file ({len(missing)} frames lack one)")
        self.frame_ids = ids
        self.intrinsics = self._read_intrinsics()
        self.stamps_s = self._read_stamps()

    def _read_intrinsics(self) -> Intrinsics:
        p = self.path / INTRINSICS_FILE
        if not p.exists():
            return PRIMESENSE
        try:
            return Intrinsics.from_dict(json.loads(p.read_text()))
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{p}: bad intrinsics ({e!r})") from e

    def _read_stamps(self) -> dict[int, float] | None:
        p = self.path / STAMPS_FILE
        if not p.exists():
            return None
        try:
            a = np.loadtxt(p, dtype=np.float64, ndmin=2)
        except Exception as e:
            raise ValueError(f"{p}: cannot parse stamps ({e})") from e
        if a.shape[1] != 2 or not np.all(np.isfinite(a)):
            raise ValueError(f"{p}: need 'frame_id stamp_s' per line, got shape {a.shape}")
        return {int(i): float(t) for i, t in a}

    @property
    def gt_mesh_path(self) -> Path | None:
        p = self.path / GT_MESH_FILE
        return p if p.exists() else None

    def gt_mesh(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(vertices [V,3], faces [F,3]) of gt_mesh.ply, or None when the folder has none."""
        from nbx_edge.sim.ply import read_ply

        p = self.gt_mesh_path
        return None if p is None else read_ply(p)

    def body_poses(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(stamps_s [M], T_world_body [M,4,4]) from body_poses.txt, or None when absent."""
        p = self.path / BODY_POSES_FILE
        if not p.exists():
            return None
        from nbx_edge.frames import make_transform, quat_to_rotation

        try:
            a = np.loadtxt(p, dtype=np.float64, ndmin=2)
        except Exception as e:
            raise ValueError(f"{p}: cannot parse body poses ({e})") from e
        if a.shape[1] != 8 or not np.all(np.isfinite(a)):
            raise ValueError(f"{p}: need 'stamp_s tx ty tz qw qx qy qz' per line, got shape {a.shape}")
        return a[:, 0].copy(), np.stack([make_transform(quat_to_rotation(r[4:8]), r[1:4]) for r in a])

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, index: int) -> Frame:
        if isinstance(index, slice):
            raise TypeError("RedwoodFolder indexes one frame at a time; iterate over range(...) instead")
        fid = self.frame_ids[index]
        depth = read_depth_png(depth_path(self.path, fid), self.intrinsics)
        T = read_pose(pose_path(self.path, fid))
        stamp = None if self.stamps_s is None else self.stamps_s.get(fid)
        return Frame(frame_id=fid, depth_mm=depth, T_world_cam=T, stamp_s=stamp)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"RedwoodFolder({str(self.path)!r}, {len(self)} frames, {self.intrinsics.width}x{self.intrinsics.height})"


def write_redwood_folder(path, frames: Iterable[Frame], intrinsics: Intrinsics = PRIMESENSE, mesh=None, body_poses=None, progress: bool = False) -> int:
    """Write frames (depth PNG + pose per frame, stamps.txt when the frames have stamps),
    intrinsics.json, gt_mesh.ply when mesh = (vertices, faces) is given and body_poses.txt when
    body_poses = (stamps_s [M], T_world_body [M,4,4]) is given. Returns the number of frames."""
    from nbx_edge.frames import rotation_to_quat

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / INTRINSICS_FILE).write_text(json.dumps(intrinsics.as_dict(), indent=2) + "\n")
    stamps = []
    n = 0
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc=f"writing {path.name}", unit="frame")
    for f in frames:
        if not 0 <= int(f.frame_id) <= 999_999:
            raise ValueError(f"frame id {f.frame_id} does not fit the 6-digit frame-XXXXXX names")
        if f.depth_mm.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(f"frame {f.frame_id}: depth is {f.depth_mm.shape}, intrinsics say {(intrinsics.height, intrinsics.width)}")
        write_depth_png(depth_path(path, f.frame_id), f.depth_mm)
        write_pose(pose_path(path, f.frame_id), f.T_world_cam)
        if f.stamp_s is not None:
            stamps.append((f.frame_id, f.stamp_s))
        n += 1
    if stamps:
        with open(path / STAMPS_FILE, "w") as fh:
            fh.writelines(f"{i:d} {t:.9f}\n" for i, t in stamps)
    if mesh is not None:
        from nbx_edge.sim.ply import write_ply

        write_ply(path / GT_MESH_FILE, *mesh)
    if body_poses is not None:
        t, T = body_poses
        rows = [np.concatenate([[ti], Ti[:3, 3], rotation_to_quat(Ti[:3, :3])]) for ti, Ti in zip(t, T)]
        np.savetxt(path / BODY_POSES_FILE, np.array(rows), fmt="%.9f")
    return n
