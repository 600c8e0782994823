"""Intel RealSense depth through pyrealsense2 (optional extra ``realsense``).

Gives the device's own intrinsics and depth scale; stamps are converted from the librealsense
clock to ours at the first frame (the offset is held, so a stamp keeps its capture-time meaning).
"""

from __future__ import annotations

import time

import numpy as np

from nbx_edge.depth.base import DepthFrame, SourceGone
from nbx_edge.intrinsics import Intrinsics


class RealSenseSource:
    def __init__(self, serial: str | None = None, width: int = 640, height: int = 480, fps: int = 30):
        self.serial, self.width, self.height, self.fps = serial, width, height, fps
        self.name = f"realsense:{serial or 'any'}"
        self.pipeline = None
        self.intrinsics: Intrinsics | None = None
        self.depth_scale_m = 0.001
        self._offset_s: float | None = None

    def open(self) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError as e:
            raise ImportError("RealSense input needs pyrealsense2: pip install 'nbx-edge[realsense]' "
                              "(or use the camera's V4L2 depth node /dev/videoN)") from e
        cfg = rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        pipe = rs.pipeline()
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise SourceGone(19, f"RealSense {self.serial or ''}: {e}") from e
        self.pipeline = pipe
        self.depth_scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
        k = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self.intrinsics = Intrinsics(k.width, k.height, k.fx, k.fy, k.ppx, k.ppy)
        self._offset_s = None

    def read(self, timeout_s: float) -> DepthFrame | None:
        if self.pipeline is None:
            raise SourceGone(9, "RealSense pipeline not open")
        try:
            ok, frames = self.pipeline.try_wait_for_frames(int(max(1, timeout_s * 1000)))
        except RuntimeError as e:
            raise SourceGone(19, f"RealSense: {e}") from e
        if not ok:
            return None
        d = frames.get_depth_frame()
        if not d:
            return None
        now = time.monotonic()
        ts = d.get_timestamp() * 1e-3
        if self._offset_s is None:
            self._offset_s = now - ts
        depth = np.asanyarray(d.get_data()).astype(np.uint16, copy=True)
        return DepthFrame(depth, ts + self._offset_s, self.depth_scale_m, self.intrinsics, int(d.get_frame_number()))

    def close(self) -> None:
        if self.pipeline is not None:
            try:
                self.pipeline.stop()
            except RuntimeError:
                pass
            self.pipeline = None
