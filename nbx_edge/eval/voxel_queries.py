"""Dense tri-state voxel grid (unknown / free / occupied) and its planner queries.

Used for the TSDF baseline, so that it answers `is_free_batch` with the same semantics as
`Edge.is_free_batch`: a segment with radius r is free only if every voxel whose centre lies within
r of the segment is known free (unknown counts as blocked unless unknown_is_free). Implemented
ESDF-style: the Euclidean distance transform (scipy) of the blocked voxels, then the minimum of
that distance along the segment, sampled at half the voxel size.
Voxel i (integer index [3] on a global lattice) has its centre at i * voxel_size_m (Open3D).
"""

from __future__ import annotations

import numpy as np

UNKNOWN, FREE, OCCUPIED = 0, 1, 2
_PAD_RADIUS_M = 0.5  # grids are padded for radii up to this once (one distance transform)


def segment_samples(segments: np.ndarray, spacing_m: float):
    """Points along each segment [N,2,3] at most spacing_m apart (both ends included).

    Returns (points [S,3], starts [N]) where the samples of segment i are points[starts[i]:starts[i+1]].
    """
    segments = np.asarray(segments, dtype=np.float64)
    if segments.ndim != 3 or segments.shape[1:] != (2, 3):
        raise ValueError(f"segments must have shape [N, 2, 3], got {segments.shape}")
    length = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
    counts = np.ceil(length / spacing_m).astype(np.int64) + 1
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    seg_id = np.repeat(np.arange(len(segments)), counts)
    t = (np.arange(counts.sum()) - starts[seg_id]) / np.maximum(counts[seg_id] - 1, 1)
    a, b = segments[seg_id, 0], segments[seg_id, 1]
    return a + t[:, None] * (b - a), starts


class VoxelStateGrid:
    """states [X,Y,Z] uint8 (UNKNOWN/FREE/OCCUPIED); states[0,0,0] is lattice index origin_index [3]."""

    def __init__(self, states: np.ndarray, origin_index: np.ndarray, voxel_size_m: float):
        self.states = np.asarray(states, dtype=np.uint8)
        self.origin_index = np.asarray(origin_index, dtype=np.int64)
        self.voxel_size_m = float(voxel_size_m)
        self._clearance_cache: dict = {}

    @classmethod
    def from_voxels(cls, indices: np.ndarray, states: np.ndarray, voxel_size_m: float) -> "VoxelStateGrid":
        """Grid from sparse voxels: lattice indices [N,3] int and their states [N]; others UNKNOWN."""
        indices = np.asarray(indices, dtype=np.int64)
        if len(indices) == 0:
            return cls(np.zeros((1, 1, 1), np.uint8), np.zeros(3, np.int64), voxel_size_m)
        lo = indices.min(axis=0)
        shape = indices.max(axis=0) - lo + 1
        grid = np.zeros(shape, dtype=np.uint8)
        grid[tuple((indices - lo).T)] = states
        return cls(grid, lo, voxel_size_m)

    def state_at(self, points: np.ndarray) -> np.ndarray:
        """State [N] of the voxel nearest to each point [N,3]; outside the grid: UNKNOWN."""
        idx = np.rint(np.asarray(points) / self.voxel_size_m).astype(np.int64) - self.origin_index
        inside = np.all((idx >= 0) & (idx < self.states.shape), axis=1)
        out = np.full(len(idx), UNKNOWN, dtype=np.uint8)
        out[inside] = self.states[tuple(idx[inside].T)]
        return out

    def _clearance(self, unknown_is_free: bool, pad: int) -> np.ndarray:
        """Distance (m) from each voxel of the grid padded by `pad` to the nearest blocked voxel."""
        key = (unknown_is_free, pad)
        if key not in self._clearance_cache:
            from scipy.ndimage import distance_transform_edt

            blocked = self.states == OCCUPIED if unknown_is_free else self.states != FREE
            # Outside the grid is unknown: blocked unless unknown_is_free.
            blocked = np.pad(blocked, pad, constant_values=not unknown_is_free)
            self._clearance_cache = {key: distance_transform_edt(~blocked, sampling=self.voxel_size_m)}
        return self._clearance_cache[key]

    def is_free_batch(self, segments: np.ndarray, radius_m: float, unknown_is_free: bool = False) -> np.ndarray:
        """bool [N]: segment i ([N,2,3], metres) with radius radius_m passes only known-free voxels."""
        if radius_m < 0:
            raise ValueError(f"radius_m must be >= 0, got {radius_m}")
        segments = np.asarray(segments, dtype=np.float64)
        if len(segments) == 0:
            return np.zeros(0, dtype=bool)
        pad = int(np.ceil(max(radius_m, _PAD_RADIUS_M) / self.voxel_size_m)) + 2
        clearance = self._clearance(unknown_is_free, pad)
        points, starts = segment_samples(segments, 0.5 * self.voxel_size_m)
        idx = np.rint(points / self.voxel_size_m).astype(np.int64) - self.origin_index + pad
        inside = np.all((idx >= 0) & (idx < clearance.shape), axis=1)
        dist = np.full(len(points), np.inf if unknown_is_free else 0.0)
        dist[inside] = clearance[tuple(idx[inside].T)]
        return np.minimum.reduceat(dist, starts) > radius_m
