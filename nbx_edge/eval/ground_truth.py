"""Ground truth of an evaluation sequence: a reference surface, its observed part, the floor, and
exact segment clearances for the planner-safety metric (world frame of the sequence, metres).

- Simulator: the scene's exact mesh; clearance from the exact signed distance field.
- Redwood: no GT mesh is released with these frames, so the reference is a TSDF fusion of all the
  sequence's frames with clean poses at `reference_voxel_m` (1 cm default), which is observed
  area only by construction. This favours the TSDF baselines at sigma_T = 0 (same method, same
  poses, finer voxels). The mesh is cached under the output directory (never in git), keyed by
  frames, poses and settings. Clearance: 0 where a segment crosses the mesh (ray cast), else the
  smallest distance from the segment to the mesh.
For both, the GT samples used for completeness/recall are trimmed to the observed area: samples
farther than `trim_m` from every clean input point are dropped (the paper trims its GT mesh to the
area the inputs cover). Accuracy measures against the whole GT surface.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nbx_edge.eval.metrics import floor_mask, nearest_distances, sample_surface
from nbx_edge.eval.sequences import EvalSequence, observed_points
from nbx_edge.eval.voxel_queries import segment_samples


@dataclass(frozen=True)
class GroundTruthConfig:
    n_samples: int = 500_000          # samples per mesh (observed GT samples and every prediction)
    trim_m: float = 0.05              # GT samples farther than this from the clean inputs are unobserved
    reference_voxel_m: float = 0.01   # Redwood reference TSDF voxel
    seed: int = 0


@dataclass
class GroundTruth:
    vertices: np.ndarray        # [V,3]
    faces: np.ndarray           # [F,3]
    points: np.ndarray          # [M,3] observed GT samples
    is_floor: np.ndarray        # [M] bool
    floor_height_m: float
    up_axis: int
    kind: str                   # "exact mesh (simulator)" | "TSDF reference ..."
    _sequence: EvalSequence

    @property
    def mesh(self):
        return self.vertices, self.faces

    def clearance(self, segments: np.ndarray) -> np.ndarray:
        """[N] smallest distance (m) from each segment [N,2,3] to the GT surface; <= 0 if it hits.

        Simulator: exact SDF sampled every 2.5 mm (thin structures are >= 1 cm thick). Mesh: a ray
        cast for crossings plus the mesh distance sampled every 1 cm (error <= 5 mm)."""
        scene = self._sequence.scene
        if scene is not None:
            points, starts = segment_samples(segments, 0.0025)
            return np.minimum.reduceat(scene.sdf(points), starts)
        points, starts = segment_samples(segments, 0.01)
        import open3d as o3d

        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(np.ascontiguousarray(self.vertices, np.float32), np.ascontiguousarray(self.faces, np.uint32))
        d = rc.compute_distance(np.ascontiguousarray(points, np.float32)).numpy().astype(np.float64)
        clear = np.minimum.reduceat(d, starts)
        seg = np.asarray(segments, np.float64)
        vec = seg[:, 1] - seg[:, 0]
        length = np.linalg.norm(vec, axis=1)
        rays = np.concatenate([seg[:, 0], vec / np.maximum(length, 1e-12)[:, None]], axis=1).astype(np.float32)
        t_hit = rc.cast_rays(rays)["t_hit"].numpy()
        clear[t_hit <= length] = 0.0
        return clear


def estimate_floor_height(points: np.ndarray, normals: np.ndarray, up_axis: int, bin_m: float = 0.02) -> float:
    """Floor level: the most populated bin_m slab of upward/downward-facing samples in the lowest metre."""
    flat = np.abs(normals[:, up_axis]) >= np.cos(np.radians(30.0))
    h = points[flat, up_axis] if flat.any() else points[:, up_axis]
    lo = np.percentile(h, 0.5)
    h = h[(h >= lo) & (h < lo + 1.0)]
    counts, edges = np.histogram(h, bins=max(1, int(np.ceil((h.max() - h.min()) / bin_m))))
    k = int(np.argmax(counts))
    return float(0.5 * (edges[k] + edges[k + 1]))


def redwood_reference_mesh(seq: EvalSequence, voxel_m: float, cache_dir: Path | None, progress: bool = True):
    """(vertices, faces) of the clean-pose TSDF fusion of all frames of seq at voxel_m (cached)."""
    key = hashlib.sha1(json.dumps([seq.name, seq.frame_ids, voxel_m]).encode()
                       + np.ascontiguousarray(seq.T_world_cam).tobytes()).hexdigest()[:16]
    path = None if cache_dir is None else Path(cache_dir) / f"reference_{key}.npz"
    if path is not None and path.exists():
        with np.load(path) as z:
            return z["vertices"], z["faces"]
    from tqdm import tqdm

    from nbx_edge.eval.tsdf import TsdfConfig, TsdfMap

    tsdf = TsdfMap(TsdfConfig(voxel_size_m=voxel_m, carve_free_space=False))
    for depth, T in tqdm(list(zip(seq.depth_mm, seq.T_world_cam)), desc=f"reference TSDF {voxel_m * 100:g} cm",
                         unit="frame", disable=not progress):
        tsdf.integrate(depth, T, seq.intrinsics)
    V, F = tsdf.mesh()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, vertices=V, faces=F)
    return V, F


def build_ground_truth(seq: EvalSequence, config: GroundTruthConfig = GroundTruthConfig(),
                       cache_dir: Path | None = None, progress: bool = True) -> GroundTruth:
    """Reference surface + observed GT samples + floor for seq (see the module docstring)."""
    if seq.scene is not None:
        V, F = seq.scene.mesh()
        kind = "exact mesh (simulator)"
    else:
        V, F = redwood_reference_mesh(seq, config.reference_voxel_m, cache_dir, progress)
        kind = f"TSDF reference, {config.reference_voxel_m * 100:g} cm, clean poses, all {len(seq)} frames"
    if len(F) == 0:
        raise ValueError(f"{seq.name}: the ground-truth mesh is empty")
    seen = observed_points(seq)
    n = config.n_samples
    for _ in range(3):  # oversample until about n_samples observed samples remain (<= 20x)
        points, normals = sample_surface(V, F, n, seed=config.seed)
        observed = nearest_distances(points, seen, upper_bound_m=config.trim_m) < config.trim_m
        frac = max(observed.mean(), 1e-6)
        if frac * n >= 0.9 * config.n_samples or n >= 20 * config.n_samples:
            break
        n = int(min(20 * config.n_samples, np.ceil(config.n_samples / frac)))
    points, normals = points[observed][: config.n_samples], normals[observed][: config.n_samples]
    if len(points) == 0:
        raise ValueError(f"{seq.name}: no ground-truth surface lies within {config.trim_m} m of the inputs")
    floor = seq.floor_height_m if seq.floor_height_m is not None else estimate_floor_height(points, normals, seq.up_axis)
    return GroundTruth(vertices=V, faces=F, points=points,
                       is_floor=floor_mask(points, normals, seq.up_axis, floor), floor_height_m=float(floor),
                       up_axis=seq.up_axis, kind=kind, _sequence=seq)
