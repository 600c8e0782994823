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
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nbx_edge.eval.sequences import EvalSequence

METHODS = ("nbx", "nbx05", "tsdf2", "tsdf4")
LABELS = {"nbx": "nbx-edge (1 m)", "nbx05": "nbx-edge (0.5 m)", "tsdf2": "TSDF (0.02 m)", "tsdf4": "TSDF (0.04 m)"}


@dataclass
class MethodOptions:
    models_dir: str | None = None        # exported ONNX models (None: nbx_edge default)
    model_precision: str = "int8"
    sampling_ratio: float = 0.05         # nbx input fraction (paper Table 3: 0.05/0.1/0.5/1.0)
    queries_per_axis: int | None = None  # None: the configuration's default (25 at 1 m)
    decode_every_frame: bool = False     # False: decode once at the end (the paper's reconstruction
    #                                      runs); True: the onboard behaviour, every dirty voxel per frame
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


class NbxMethod:
    def __init__(self, seq: EvalSequence, options: MethodOptions, half_metre: bool = False):
        from nbx_edge.config import EdgeConfig
        from nbx_edge.edge import Edge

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
        self.intrinsics = seq.intrinsics
        self.edge = Edge(EdgeConfig(**kw), models=options.models_dir)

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
    raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
