"""Replay of a depth folder as a live source: Redwood-style (``nbx_edge.dataset.RedwoodFolder``:
frame-XXXXXX.depth.png + .pose.txt) or TUM RGB-D style (``depth.txt`` listing
"timestamp depth/xxx.png", 16-bit PNGs at 5000 units per metre, optional ``groundtruth.txt``
"timestamp tx ty tz qx qy qz qw" matched to the nearest stamp within 20 ms).

Frames are stamped on our clock when emitted and carry the folder's camera pose (``T_map_cam``,
used when no MAVLink link is given). ``rate_hz`` 0 replays as fast as the mapper takes frames;
otherwise at that rate. The end of the folder raises EndOfStream.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from nbx_edge.depth.base import DepthFrame, EndOfStream
from nbx_edge.frames import make_transform, quat_to_rotation
from nbx_edge.intrinsics import PRIMESENSE, Intrinsics

TUM_DEPTH_SCALE_M = 1.0 / 5000.0
TUM_MATCH_S = 0.02


class _TumFolder:
    def __init__(self, path: Path):
        self.path = path
        rows = [ln.split() for ln in (path / "depth.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        if not rows or any(len(r) < 2 for r in rows):
            raise ValueError(f"{path / 'depth.txt'}: need 'timestamp filename' lines")
        self.stamps = np.array([float(r[0]) for r in rows])
        self.files = [path / r[1] for r in rows]
        self.intrinsics = PRIMESENSE
        self.poses = None
        gt = path / "groundtruth.txt"
        if gt.exists():
            a = np.loadtxt(gt, comments="#", ndmin=2)
            if a.shape[1] != 8:
                raise ValueError(f"{gt}: need 'timestamp tx ty tz qx qy qz qw' lines, got {a.shape[1]} columns")
            self.poses = a

    def __len__(self) -> int:
        return len(self.files)

    def get(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        from nbx_edge.dataset import read_depth_png

        depth = read_depth_png(self.files[i])
        T = None
        if self.poses is not None:
            j = int(np.argmin(np.abs(self.poses[:, 0] - self.stamps[i])))
            if abs(self.poses[j, 0] - self.stamps[i]) <= TUM_MATCH_S:
                tx, ty, tz, qx, qy, qz, qw = self.poses[j, 1:]
                T = make_transform(quat_to_rotation([qw, qx, qy, qz]), [tx, ty, tz])
        return depth, T


class FolderSource:
    def __init__(self, path: str, rate_hz: float = 0.0, loop: bool = False):
        self.path = Path(path)
        self.name = f"folder:{path}"
        self.rate_hz, self.loop = rate_hz, loop
        self._data = None
        self._index = 0
        self._next_emit = 0.0
        self.intrinsics: Intrinsics | None = None

    def open(self) -> None:
        if self._data is not None:
            return
        if (self.path / "depth.txt").exists():
            self._data = _TumFolder(self.path)
            self.depth_scale_m = TUM_DEPTH_SCALE_M
        else:
            from nbx_edge.dataset import RedwoodFolder

            self._data = RedwoodFolder(self.path)
            self.depth_scale_m = 0.001
        self.intrinsics = self._data.intrinsics

    def __len__(self) -> int:
        self.open()
        return len(self._data)

    def read(self, timeout_s: float) -> DepthFrame | None:
        self.open()
        if self._index >= len(self._data):
            if not self.loop:
                raise EndOfStream(str(self.path))
            self._index = 0
        if self.rate_hz > 0:
            wait = self._next_emit - time.monotonic()
            if wait > timeout_s:
                time.sleep(max(0.0, timeout_s))
                return None
            time.sleep(max(0.0, wait))
            self._next_emit = max(self._next_emit + 1.0 / self.rate_hz, time.monotonic())
        i = self._index
        self._index += 1
        if isinstance(self._data, _TumFolder):
            depth, T = self._data.get(i)
        else:
            f = self._data[i]
            depth, T = f.depth_mm, f.T_world_cam
        return DepthFrame(depth, time.monotonic(), self.depth_scale_m, self.intrinsics, i, T)

    def close(self) -> None:
        pass  # files are opened per frame; the position is kept so a reopen resumes
