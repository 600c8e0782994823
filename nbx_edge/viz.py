"""Optional live view with rerun-sdk (extra ``viz``): ``nbx-edge run --rerun save:PATH.rrd`` or
``--rerun connect[:URL]`` (a running viewer, default its local gRPC address).

Logs, per integrated frame (timeline ``frame``, and ``capture_s``): the depth image under a
pinhole camera at its pose, the camera path, every ``cells_every`` frames the occupied occupancy
nodes within ``cells_radius_m`` of the camera, and planner queries answered by the query service
(green free, red not free).
"""

from __future__ import annotations

import numpy as np


def _rerun():
    try:
        import rerun as rr
    except ImportError as e:
        raise ImportError("--rerun needs rerun-sdk: pip install 'nbx-edge[viz]'") from e
    return rr


class RerunLogger:
    def __init__(self, spec: str, map_frame: str = "ned", cells_every: int = 5, cells_radius_m: float = 3.0,
                 cells_step_m: float = 0.08):
        rr = _rerun()
        self.rr = rr
        rr.init("nbx-edge", spawn=False)
        if spec.startswith("save:") and len(spec) > 5:
            rr.save(spec[5:])
        elif spec == "connect" or spec.startswith("connect:"):
            rr.connect_grpc(spec[8:] or None)
        else:
            raise ValueError(f"--rerun must be save:PATH.rrd or connect[:URL], got {spec!r}")
        up = rr.ViewCoordinates.RIGHT_HAND_Z_DOWN if map_frame == "ned" else rr.ViewCoordinates.RIGHT_HAND_Z_UP
        rr.log("world", up, static=True)
        self.cells_every, self.cells_radius_m, self.cells_step_m = cells_every, cells_radius_m, cells_step_m
        self.path: list[np.ndarray] = []
        self.frames = 0

    def log_frame(self, index: int, frame, T_map_cam: np.ndarray, intrinsics, edge) -> None:
        rr = self.rr
        rr.set_time("frame", sequence=index)
        rr.set_time("capture_s", duration=float(frame.stamp_s))
        rr.log("world/camera", rr.Transform3D(translation=T_map_cam[:3, 3], mat3x3=T_map_cam[:3, :3]))
        rr.log("world/camera/depth", rr.Pinhole(focal_length=[intrinsics.fx, intrinsics.fy],
                                                principal_point=[intrinsics.cx, intrinsics.cy],
                                                width=intrinsics.width, height=intrinsics.height,
                                                camera_xyz=rr.ViewCoordinates.RDF))
        rr.log("world/camera/depth", rr.DepthImage(frame.depth, meter=1.0 / frame.depth_scale_m))
        self.path.append(T_map_cam[:3, 3].copy())
        rr.log("world/path", rr.LineStrips3D([np.array(self.path)]))
        self.frames += 1
        if self.frames % self.cells_every == 1 or self.cells_every == 1:
            self.log_cells(edge, T_map_cam[:3, 3])

    def log_cells(self, edge, center: np.ndarray) -> None:
        from nbx_edge.edge import OCCUPIED

        r, s = self.cells_radius_m, self.cells_step_m
        ax = np.arange(-r, r + 1e-9, s)
        g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3) + center
        _, state = edge.occupancy(g)
        occ = g[state == OCCUPIED]
        self.rr.log("world/occupied", self.rr.Points3D(occ, radii=s / 2, colors=[200, 120, 40]))

    def log_queries(self, segments: np.ndarray, free: np.ndarray) -> None:
        segs = np.asarray(segments)[:200]
        ok = np.asarray(free, bool).reshape(-1)[:200]
        colors = np.where(ok[:, None], [[40, 200, 60]], [[220, 40, 40]])
        self.rr.log("world/queries", self.rr.LineStrips3D(list(segs), colors=colors))

    def close(self) -> None:
        self.rr.disconnect()
