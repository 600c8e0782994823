"""The mapping methods under test, behind one interface (world frame of the sequence, metres).

    m = get_method("tsdf2", seq, options)   # "nbx", "nbx05", "tsdf2", "tsdf4"
    for depth, T in frames: m.integrate(depth, T)
    m.finish(); V, F = m.mesh(); free = m.is_free_batch(segments, radius_m, unknown_is_free=False)

- nbx: nbx-edge `Edge` in the paper's CPU configuration (1 m voxels, 1.2 m input volumes, 25^3
  queries, 5% input, 5% update threshold) with the models of `options.models_dir`; Redwood passes
  its world frame (already aligned by A) as the network frame (T_net_map = identity).
- nbx05: the paper's 0.5 m configuration (0.5 m voxels, 0.7 m input volumes, 13^3 queries ~ the
  same 4 cm node spacing) with the same models, no retraining (Table 1 top block). Without the
  paper's boundary interpolation: the runtime does not implement `boundary_interpolation` yet.
- tsdf2 / tsdf4: Open3D TSDF at 2 cm / 4 cm on full point clouds (nbx_edge.eval.tsdf).
- static: the paper's "static fusion" baseline (its Table 2, ConvONet-style): the same 5% samples
  of every frame are accumulated with their (noisy) poses and each voxel's accumulated points are
  encoded once at the end and decoded directly (no fusion net; every voxel with points is
  encoded). The accumulated cloud is capped at `static_max_points` (random subset) to bound
  encoder memory. It has no free-space carving, so it answers no planner queries (rates n/a).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nbx_edge.eval.sequences import EvalSequence

METHODS = ("nbx", "nbx05", "tsdf2", "tsdf4", "static")
LABELS = {"nbx": "nbx-edge (1 m)", "nbx05": "nbx-edge (0.5 m)", "static": "static fusion (1 m)", "tsdf2": "TSDF (0.02 m)", "tsdf4": "TSDF (0.04 m)"}


@dataclass
class MethodOptions:
    models_dir: str | None = None        # exported ONNX models (None: nbx_edge default)
    model_precision: str = "int8"
    sampling_ratio: float = 0.05         # nbx input fraction (paper Table 3: 0.05/0.1/0.5/1.0)
    queries_per_axis: int | None = None  # None: the configuration's default (25 at 1 m)
    decode_every_frame: bool = False     # False: decode once at the end (the paper's reconstruction
    #                                      runs); True: the onboard behaviour, every dirty voxel per frame
    static_max_points: int = 1_000_000   # cap on the accumulated cloud of the static baseline
    seed: int = 0                        # static baseline's per-frame sampling
    edge_overrides: dict = field(default_factory=dict)  # any other EdgeConfig fields


class TsdfMethod:
    def __init__(self, seq: EvalSequence, voxel_size_m: float):
        from nbx_edge.eval.tsdf import TsdfConfig, TsdfMap

        self.intrinsics = seq.intrinsics
        self.map = TsdfMap(TsdfConfig(voxel_size_m=voxel_size_m))

    def integrate(self, depth_mm: np.ndarray, T_world_cam: np.ndarray) -> None:
        self.map.integrate(depth_mm, T_world_cam, self.intrinsics)

    def finish(self) -> None:
        self.map.voxel_states()  # build the query grid now, so its cost is counted as mapping time

    def mesh(self):
        return self.map.mesh()

    def stats(self) -> dict:
        return {"blocks": self.map.n_blocks, "block_voxels": self.map.config.block_resolution ** 3}

    def is_free_batch(self, segments, radius_m: float, unknown_is_free: bool = False) -> np.ndarray:
        return self.map.is_free_batch(segments, radius_m, unknown_is_free)


def edge_config(seq: EvalSequence, options: MethodOptions, half_metre: bool = False, **overrides):
    """EdgeConfig of an nbx method for seq (CPU configuration, or the 0.5 m one)."""
    from nbx_edge.config import EdgeConfig

    kw = dict(T_net_map=np.asarray(seq.T_net_world).tolist(), sampling_ratio=options.sampling_ratio,
              model_precision=options.model_precision)
    if half_metre:
        kw.update(voxel_size_m=0.5, input_size_m=0.7)
    if options.queries_per_axis is not None:
        kw["queries_per_axis"] = options.queries_per_axis
    elif half_metre:
        kw["queries_per_axis"] = 13  # same ~4 cm node spacing as 25 per metre
    if not options.decode_every_frame:
        kw["decode_max_voxels_per_frame"] = 1  # 0 would mean "all"; 1 defers nearly all to flush()
    kw.update(options.edge_overrides)
    kw.update(overrides)
    return EdgeConfig(**kw)


class NbxMethod:
    def __init__(self, seq: EvalSequence, options: MethodOptions, half_metre: bool = False):
        from nbx_edge.edge import Edge

        self.intrinsics = seq.intrinsics
        self.edge = Edge(edge_config(seq, options, half_metre), models=options.models_dir)

    def integrate(self, depth_mm: np.ndarray, T_world_cam: np.ndarray) -> None:
        self.edge.integrate(depth_mm, T_world_cam, self.intrinsics)

    def finish(self) -> None:
        self.edge.flush()

    def mesh(self):
        from nbx_edge.sim.ply import read_ply

        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "map.ply"
            info = self.edge.export_mesh(path)
            if info["faces"] == 0:
                return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
            return read_ply(path)

    def is_free_batch(self, segments, radius_m: float, unknown_is_free: bool = False) -> np.ndarray:
        return self.edge.is_free_batch(segments, radius_m, unknown_is_free)

    def stats(self) -> dict:
        s = self.edge.stats()
        return {"stage_ms_total": s["stage_ms_total"], "voxels_encoded_total": s["voxels_encoded_total"],
                "voxels_decoded_total": s["voxels_decoded_total"], "map_bytes": s["map_bytes"]}


class _NoFusion:
    """Nets with the fusion step replaced by the identity (static fusion decodes raw latents)."""

    def __init__(self, nets):
        self._nets = nets

    def __getattr__(self, name):
        return getattr(self._nets, name)

    def fuse(self, latent_mean):
        return np.ascontiguousarray(latent_mean, dtype=np.float32)


class StaticMethod(NbxMethod):
    def __init__(self, seq: EvalSequence, options: MethodOptions):
        from nbx_edge.edge import Edge, get_nets

        cfg = edge_config(seq, options, voxel_update_threshold=0.0, carve_free_space=False)
        self.intrinsics = seq.intrinsics
        self.edge = Edge(cfg, models=_NoFusion(get_nets(cfg, options.models_dir)))
        self.sampling_ratio = options.sampling_ratio
        self.max_points = options.static_max_points
        self.rng = np.random.default_rng(options.seed)
        self.points: list[np.ndarray] = []

    def integrate(self, depth_mm: np.ndarray, T_world_cam: np.ndarray) -> None:
        from nbx_edge.eval.sequences import camera_points

        p = camera_points(depth_mm, self.intrinsics, depth_max_m=self.edge.config.depth_max_m)
        p = p[self.rng.choice(len(p), size=int(len(p) * self.sampling_ratio), replace=False)]
        self.points.append((p @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]).astype(np.float32))

    def finish(self) -> None:
        pts = np.concatenate(self.points) if self.points else np.zeros((0, 3), np.float32)
        if len(pts) > self.max_points:
            pts = pts[self.rng.choice(len(pts), size=self.max_points, replace=False)]
        self.points = []
        if len(pts):
            self.edge.integrate_points(pts, pts.mean(axis=0))
        self.edge.flush()

    def is_free_batch(self, segments, radius_m: float, unknown_is_free: bool = False):
        return None


def get_method(name: str, seq: EvalSequence, options: MethodOptions = MethodOptions()):
    """A fresh, empty map of method `name` (one of METHODS) for sequence seq."""
    if name == "tsdf2":
        return TsdfMethod(seq, 0.02)
    if name == "tsdf4":
        return TsdfMethod(seq, 0.04)
    if name == "nbx":
        return NbxMethod(seq, options)
    if name == "nbx05":
        return NbxMethod(seq, options, half_metre=True)
    if name == "static":
        return StaticMethod(seq, options)
    raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
