"""TSDF fusion baseline (the role Voxblox plays in the paper), on Open3D's VoxelBlockGrid (CPU).

Every frame is fused with all its points (no sampling). Like Voxblox with voxel carving, each
frame also allocates the blocks its rays pass through (pixels on a stride, sampled every half block),
so free space in front of surfaces is observed (tsdf = +1), not only the truncation band.
Frames: T_world_cam [4,4] maps camera optical points into the (gravity-aligned) world frame.

Tri-state semantics for planner queries (documented in the README): a voxel is UNKNOWN if not
allocated or its weight is 0; OCCUPIED if its signed distance is < half a voxel (surface within
half a voxel of its centre, or behind the surface within the truncation band); FREE otherwise.
Open3D's `ScalableTSDFVolume` is not used: with open3d 0.20 it returns empty meshes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbx_edge.eval.voxel_queries import FREE, OCCUPIED, UNKNOWN, VoxelStateGrid
from nbx_edge.intrinsics import Intrinsics

_KEY_OFFSET, _KEY_MASK = 1 << 20, (1 << 21) - 1  # block coordinates packed into one int64 key


@dataclass(frozen=True)
class TsdfConfig:
    voxel_size_m: float = 0.02
    truncation_voxels: float = 4.0     # truncation distance = truncation_voxels * voxel_size_m
    depth_max_m: float = 3.0           # same depth truncation as the NeuralBlox input
    block_resolution: int = 16         # voxels per block edge
    carve_free_space: bool = True
    carve_pixel_stride: int = 8        # ray subsampling for allocating free-space blocks
    mesh_weight_threshold: float = 0.5  # voxels with less weight are ignored by marching cubes

    def __post_init__(self):
        if not self.voxel_size_m > 0:
            raise ValueError(f"voxel_size_m must be > 0, got {self.voxel_size_m}")
        if not self.truncation_voxels >= 1:
            raise ValueError(f"truncation_voxels must be >= 1, got {self.truncation_voxels}")


class TsdfMap:
    """Incremental TSDF map: integrate(depth_mm, T_world_cam, intrinsics), then mesh() / is_free_batch()."""

    def __init__(self, config: TsdfConfig = TsdfConfig()):
        import open3d as o3d
        import open3d.core as o3c

        self.config = config
        self._o3d, self._o3c = o3d, o3c
        self._vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
            attr_channels=((1), (1)), voxel_size=config.voxel_size_m,
            block_resolution=config.block_resolution, block_count=4096, device=o3c.Device("CPU:0"))
        self._grid: VoxelStateGrid | None = None

    def integrate(self, depth_mm: np.ndarray, T_world_cam: np.ndarray, intrinsics: Intrinsics) -> None:
        """Fuse one depth image [H,W] uint16 (mm, 0 = invalid) taken from pose T_world_cam [4,4]."""
        o3d, o3c, c = self._o3d, self._o3c, self.config
        depth_mm = np.ascontiguousarray(depth_mm)
        if depth_mm.dtype != np.uint16 or depth_mm.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(f"depth must be uint16 [{intrinsics.height},{intrinsics.width}] in mm, "
                             f"got {depth_mm.dtype} {depth_mm.shape}")
        K = o3c.Tensor(intrinsics.matrix, o3c.float64)
        extrinsic = o3c.Tensor(np.linalg.inv(T_world_cam), o3c.float64)
        depth = o3d.t.geometry.Image(o3c.Tensor(depth_mm))
        blocks = self._vbg.compute_unique_block_coordinates(
            depth, K, extrinsic, 1000.0, c.depth_max_m, c.truncation_voxels).numpy()
        if c.carve_free_space:
            blocks = np.concatenate([blocks, self._ray_blocks(depth_mm, T_world_cam, intrinsics)])
        blocks = o3c.Tensor(np.ascontiguousarray(blocks, dtype=np.int32))
        self._vbg.integrate(blocks, depth, K, extrinsic, 1000.0, c.depth_max_m, c.truncation_voxels)
        self._grid = None

    def _ray_blocks(self, depth_mm, T_world_cam, intrinsics) -> np.ndarray:
        """Block coordinates [M,3] int32 crossed by the (strided) valid rays of a frame."""
        c = self.config
        s = c.carve_pixel_stride
        z = depth_mm[::s, ::s].astype(np.float64) / 1000.0
        v, u = np.mgrid[0:depth_mm.shape[0]:s, 0:depth_mm.shape[1]:s]
        ok = (z > 0) & (z < c.depth_max_m)
        z, u, v = z[ok], u[ok], v[ok]
        block_m = c.voxel_size_m * c.block_resolution
        steps = np.arange(0.0, 1.0 + 1e-9, min(1.0, 0.5 * block_m / c.depth_max_m))
        zz = z[:, None] * steps[None, :]
        x = (u[:, None] - intrinsics.cx) / intrinsics.fx * zz
        y = (v[:, None] - intrinsics.cy) / intrinsics.fy * zz
        pts = np.stack([x, y, zz], axis=-1).reshape(-1, 3)
        pts = pts @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        b = np.floor(pts / block_m).astype(np.int64) + _KEY_OFFSET
        keys = np.unique((b[:, 0] << 42) | (b[:, 1] << 21) | b[:, 2])
        b = np.stack([keys >> 42, (keys >> 21) & _KEY_MASK, keys & _KEY_MASK], axis=1) - _KEY_OFFSET
        return b.astype(np.int32)

    def mesh(self):
        """Marching-cubes surface: (vertices [V,3] float64, faces [F,3] int64), world frame."""
        if self._vbg.hashmap().size() == 0:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        m = self._vbg.extract_triangle_mesh(weight_threshold=self.config.mesh_weight_threshold)
        return (m.vertex.positions.numpy().astype(np.float64),
                m.triangle.indices.numpy().astype(np.int64).reshape(-1, 3))

    @property
    def n_blocks(self) -> int:
        """Allocated voxel blocks (block_resolution^3 voxels each)."""
        return int(self._vbg.hashmap().size())

    def voxel_states(self) -> VoxelStateGrid:
        """Dense tri-state grid of the map (cached until the next integrate)."""
        if self._grid is None:
            vs = self.config.voxel_size_m
            if self._vbg.hashmap().size() == 0:
                self._grid = VoxelStateGrid.from_voxels(np.zeros((0, 3)), np.zeros(0), vs)
                return self._grid
            coords, flat = self._vbg.voxel_coordinates_and_flattened_indices()
            flat = flat.numpy().ravel()
            tsdf = self._vbg.attribute("tsdf").numpy().reshape(-1)[flat]
            weight = self._vbg.attribute("weight").numpy().reshape(-1)[flat]
            sdf_m = tsdf * (self.config.truncation_voxels * vs)
            states = np.where(weight <= 0, UNKNOWN, np.where(sdf_m < 0.5 * vs, OCCUPIED, FREE)).astype(np.uint8)
            index = np.rint(coords.numpy() / vs).astype(np.int64)
            self._grid = VoxelStateGrid.from_voxels(index, states, vs)
        return self._grid

    def is_free_batch(self, segments: np.ndarray, radius_m: float, unknown_is_free: bool = False) -> np.ndarray:
        """bool [N] for segments [N,2,3] (world, m); see voxel_queries for the semantics."""
        return self.voxel_states().is_free_batch(segments, radius_m, unknown_is_free)

    def occupancy(self, points: np.ndarray) -> np.ndarray:
        """Tri-state [N] uint8 (voxel_queries.UNKNOWN / FREE / OCCUPIED) at points [N,3]."""
        return self.voxel_states().state_at(points)
