"""PendingPoints: the sampled points of voxels that no single frame held enough of to encode.

The CPU configuration encodes a voxel from a frame only when its input volume holds more than
voxel_update_threshold of the frame's sampled points. A voxel seen at the edge of many frames never
passes that, and its surface stays unknown to the net. Such a voxel's points (network frame, as
they were sampled) are kept here, at most ``max_points`` per voxel (the newest), until together
they pass the same threshold; the voxel is then encoded once from all of them. Entries not added
to for ``max_age_frames`` frames are dropped, which bounds the memory on a long flight.
"""

from __future__ import annotations

import numpy as np


class PendingPoints:
    """{voxel key: points [P,3] float32} with the frame each was last added to."""

    def __init__(self, max_points: int = 2048, max_age_frames: int = 100):
        self.max_points = int(max_points)
        self.max_age_frames = int(max_age_frames)
        self._points: dict[int, np.ndarray] = {}
        self._frame: dict[int, int] = {}
        self._n_points = 0  # kept as a count, so other threads may read it while the writer adds

    def __len__(self) -> int:
        return len(self._points)

    def n_points(self) -> int:
        return self._n_points

    def add(self, keys: np.ndarray, points: np.ndarray, crop_index: np.ndarray, frame: int) -> None:
        """Append points [M,3] to the voxels keys[crop_index] ([K] keys, crop_index [M] in 0..K-1)."""
        order = np.argsort(crop_index, kind="stable")
        bounds = np.searchsorted(crop_index[order], np.arange(len(keys) + 1))
        for k, key in enumerate(keys.tolist()):
            new = points[order[bounds[k]:bounds[k + 1]]]
            if not new.shape[0]:
                continue
            old = self._points.get(key)
            both = (new if old is None else np.concatenate([old, new]))[-self.max_points:]
            self._n_points += both.shape[0] - (0 if old is None else old.shape[0])
            self._points[key] = both
            self._frame[key] = frame

    def discard(self, keys) -> None:
        for key in np.asarray(keys).tolist():
            if key in self._points:
                self._n_points -= self._points.pop(key).shape[0]
                del self._frame[key]

    def take_ready(self, threshold_points: float, frame: int):
        """Remove and return the voxels holding more than threshold_points points: (keys [R] int64
        ascending, points [M,3] float32, crop_index [M] in 0..R-1); drops entries older than
        max_age_frames first."""
        for key in [k for k, f in self._frame.items() if frame - f > self.max_age_frames]:
            self.discard([key])
        ready = sorted(k for k, p in self._points.items() if p.shape[0] > threshold_points)
        pts = [self._points[k] for k in ready]
        self.discard(ready)
        if not ready:
            return np.empty(0, np.int64), np.empty((0, 3), np.float32), np.empty(0, np.int64)
        idx = np.repeat(np.arange(len(ready)), [p.shape[0] for p in pts])
        return np.asarray(ready, np.int64), np.concatenate(pts), idx
