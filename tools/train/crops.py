"""Training crops cut the way the runtime cuts them (numpy only, no torch).

A crop is voxel ``v = (i, j, k)`` of the global 1 m lattice of the y-up network frame: query
volume ``[v, v + 1) * voxel_size_m``, input volume grown by ``input_margin_m`` on every side
(1.2 m). Points stay in network-frame world coordinates (the positional encoding is taken modulo
2 cm of them), float32. Augmentation is a random rigid transform of the whole world into the
network frame (yaw about the network y axis, then a random sub-voxel lattice offset), so walls are
not lattice aligned and crops see every phase of the lattice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbx_edge.frames import make_transform
from nbx_edge.intrinsics import Intrinsics


@dataclass(frozen=True)
class CropConfig:
    """How crops, their inputs and their query points are made."""

    voxel_size_m: float = 1.0
    input_margin_m: float = 0.1
    depth_trunc_m: float = 3.0
    # A scan feeds a voxel when the input volume holds more than this fraction of the scan's
    # sampled points (the runtime's voxel update threshold) and at least min_points points.
    update_fraction: float = 0.05
    min_points: int = 32
    max_points: int = 4096
    n_uniform: int = 1024
    n_surface: int = 1024
    surface_sigmas_m: tuple[float, ...] = (0.01, 0.04)
    # Occupancy label of a query: inside the solids grown by this margin (signed distance < margin).
    # 0: the exact point-in-solid test. > 0: every observed surface gets an occupied band of this
    # depth on its free side too, so the label near a one-sided scan no longer depends on which
    # side of the surface the solid is (see models/README.md, "label_dilate_m").
    label_dilate_m: float = 0.0

    @property
    def n_queries(self) -> int:
        return self.n_uniform + self.n_surface

    @classmethod
    def from_dict(cls, d: dict | None) -> "CropConfig":
        d = dict(d or {})
        if "surface_sigmas_m" in d:
            d["surface_sigmas_m"] = tuple(float(s) for s in d["surface_sigmas_m"])
        return cls(**d)


def backproject(depth_mm: np.ndarray, intrinsics: Intrinsics, depth_trunc_m: float = 3.0) -> np.ndarray:
    """Camera-optical points [N,3] float32 of the valid pixels (0 < z < trunc) of a uint16 mm image."""
    depth_mm = np.asarray(depth_mm)
    if depth_mm.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth image is {depth_mm.shape}, intrinsics say {(intrinsics.height, intrinsics.width)}")
    z = depth_mm.astype(np.float32) / np.float32(1000.0)
    v, u = np.nonzero((z > 0) & (z < depth_trunc_m))
    z = z[v, u]
    x = (u.astype(np.float32) - np.float32(intrinsics.cx)) * z / np.float32(intrinsics.fx)
    y = (v.astype(np.float32) - np.float32(intrinsics.cy)) * z / np.float32(intrinsics.fy)
    return np.stack([x, y, z], axis=1)


def subsample(points: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A uniformly random ``int(N * fraction)`` subset of points [N,3] (the runtime's input sampling)."""
    n = int(len(points) * fraction)
    return points[rng.permutation(len(points))[:n]]


def yaw_rotation(angle_rad: float) -> np.ndarray:
    """Rotation [3,3] about the network y (up) axis."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def random_augmentation(rng: np.random.Generator, T_net_map: np.ndarray, voxel_size_m: float = 1.0) -> np.ndarray:
    """T_net_world [4,4]: map -> network frame, then a random yaw and a random lattice offset."""
    T_aug = make_transform(yaw_rotation(rng.uniform(0.0, 2.0 * np.pi)), rng.uniform(0.0, voxel_size_m, size=3))
    return T_aug @ T_net_map


def crop_bounds(voxels: np.ndarray, cfg: CropConfig) -> tuple[np.ndarray, np.ndarray]:
    """Input-volume bounds (lo [B,3], hi [B,3]) float32 of lattice voxels [B,3] int."""
    q_lo = np.asarray(voxels, dtype=np.float64) * cfg.voxel_size_m
    lo = q_lo - cfg.input_margin_m
    hi = q_lo + cfg.voxel_size_m + cfg.input_margin_m
    return lo.astype(np.float32), hi.astype(np.float32)


def voxel_members(points: np.ndarray, cfg: CropConfig) -> tuple[np.ndarray, list[np.ndarray]]:
    """Voxels whose input volume holds points [N,3]: (voxels [V,3] int64, point indices per voxel).

    Input volume of v: ``[v*s - m, (v+1)*s + m)`` per axis; a point feeds up to 8 voxels.
    """
    s, m = cfg.voxel_size_m, cfg.input_margin_m
    p = np.asarray(points, dtype=np.float64)
    lo = np.floor((p - m) / s).astype(np.int64)  # smallest v with (v+1)*s + m > p
    hi = np.floor((p + m) / s).astype(np.int64)  # largest v with v*s - m <= p
    keys, idx = [], []
    for d in np.ndindex(2, 2, 2):
        v = lo + np.array(d)
        ok = np.all(v <= hi, axis=1)
        keys.append(v[ok])
        idx.append(np.nonzero(ok)[0])
    keys = np.concatenate(keys)
    if len(keys) == 0:
        return np.zeros((0, 3), np.int64), []
    idx = np.concatenate(idx)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(inverse, kind="stable")
    splits = np.cumsum(np.bincount(inverse, minlength=len(uniq)))[:-1]
    return uniq, np.split(idx[order], splits)


def updated_voxels(points: np.ndarray, n_sampled: int, cfg: CropConfig) -> dict[tuple, np.ndarray]:
    """Voxels a scan updates at runtime: {voxel ijk tuple: point indices}, > update_fraction of n_sampled."""
    thresh = max(cfg.min_points, cfg.update_fraction * n_sampled)
    voxels, members = voxel_members(points, cfg)
    return {tuple(int(c) for c in v): ix for v, ix in zip(voxels, members) if len(ix) > thresh}


def cap_points(points: np.ndarray, cfg: CropConfig, rng: np.random.Generator) -> np.ndarray:
    """At most cfg.max_points of points [N,3], a random subset when there are more."""
    if len(points) <= cfg.max_points:
        return points
    return points[rng.choice(len(points), cfg.max_points, replace=False)]


def sample_queries(surface_points: np.ndarray, voxel, cfg: CropConfig, rng: np.random.Generator) -> np.ndarray:
    """Query points [n_uniform + n_surface, 3] float32 in the query volume of voxel.

    First n_uniform are uniform in the query volume; then perturbed surface points (isotropic
    Gaussian, sigma drawn from cfg.surface_sigmas_m) that stay inside it, topped up uniformly.
    """
    q_lo = np.asarray(voxel, dtype=np.float64) * cfg.voxel_size_m
    q_hi = q_lo + cfg.voxel_size_m
    uniform = rng.uniform(q_lo, q_hi, size=(cfg.n_uniform, 3))
    surface = np.zeros((0, 3))
    seeds = surface_points[np.all((surface_points >= q_lo) & (surface_points < q_hi), axis=1)]
    if len(seeds) and cfg.n_surface:
        pick = seeds[rng.integers(0, len(seeds), size=2 * cfg.n_surface)].astype(np.float64)
        sigma = rng.choice(np.asarray(cfg.surface_sigmas_m), size=(len(pick), 1))
        cand = pick + rng.normal(size=pick.shape) * sigma
        surface = cand[np.all((cand >= q_lo) & (cand < q_hi), axis=1)][: cfg.n_surface]
    fill = rng.uniform(q_lo, q_hi, size=(cfg.n_surface - len(surface), 3))
    return np.concatenate([uniform, surface, fill]).astype(np.float32)
