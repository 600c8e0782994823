"""Surface reconstruction metrics of the paper (Sec. "Metrics"): accuracy, completeness, recall.

All point sets are [N,3] float64 in one world frame (metres). Meshes are sampled densely and
uniformly by area with a fixed seed, with the same sample count for every method; distances run
from those samples to the closest point of the other *surface* (exact point-to-triangle distance on
Open3D's BVH), so the sample density adds no bias. The KD-tree (scipy) is used between point sets
(e.g. trimming the ground truth to the observed area).
"""

from __future__ import annotations

import numpy as np

RECALL_THRESHOLD_M = 0.05


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n_points: int, seed: int = 0):
    """Uniform area-weighted samples of a triangle mesh.

    vertices [V,3], faces [F,3] int -> (points [n,3] float64, unit face normals [n,3] float64).
    An empty mesh (or one of zero area) gives two [0,3] arrays.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    empty = np.zeros((0, 3))
    if len(faces) == 0 or n_points <= 0:
        return empty, empty
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    total = area2.sum()
    if not total > 0:
        return empty, empty
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(faces), size=n_points, p=area2 / total)
    u, v = rng.random(n_points), rng.random(n_points)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    points = a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])
    normals = cross[tri] / area2[tri, None]
    return points, normals


def nearest_distances(query: np.ndarray, reference: np.ndarray, upper_bound_m: float = np.inf) -> np.ndarray:
    """Distance [N] from each query point [N,3] to its nearest reference point [M,3] (M > 0), KD-tree;
    inf beyond upper_bound_m (much faster when most points are far)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(reference).query(query, k=1, workers=-1, distance_upper_bound=upper_bound_m)
    return d


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distance [N] from points [N,3] to the closest triangle of a mesh (Open3D BVH)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    return scene.compute_distance(np.ascontiguousarray(points, np.float32)).numpy().astype(np.float64)


def floor_mask(points: np.ndarray, normals: np.ndarray, up_axis: int, floor_height_m: float,
               band_m: float = 0.15, max_tilt_deg: float = 30.0) -> np.ndarray:
    """True [N] for floor samples: below floor_height_m + band_m with a normal within max_tilt_deg of vertical."""
    near_floor = points[:, up_axis] < floor_height_m + band_m
    horizontal = np.abs(normals[:, up_axis]) >= np.cos(np.radians(max_tilt_deg))
    return near_floor & horizontal


def recall_loss(missed: np.ndarray, map_prob: np.ndarray, tau_occ: float) -> dict:
    """Where the GT samples that recall missed lie in the map, as shares of all GT samples.

    missed [M] bool: GT sample farther than the recall threshold from the predicted surface.
    map_prob [M]: the map's P_occ at each GT sample (NaN in never-decoded voxels, 0 in voxels
    observed empty). The three shares sum to 1 - recall: ``unknown`` (the voxel was never decoded,
    e.g. below the update threshold), ``decoded_free`` (P_occ < tau_occ at the sample: a hole in
    the surface) and ``decoded_occupied`` (P_occ >= tau_occ there, but the P = tau_occ surface
    lies farther out: an occupied region thicker than the threshold around the sample).
    """
    missed = np.asarray(missed, dtype=bool)
    map_prob = np.asarray(map_prob, dtype=np.float64)
    if map_prob.shape != missed.shape:
        raise ValueError(f"map_prob must have shape {missed.shape}, got {map_prob.shape}")
    unknown = np.isnan(map_prob)
    occupied = map_prob >= tau_occ  # False where NaN (unknown)
    n = max(len(missed), 1)
    return {"unknown": float((missed & unknown).sum() / n),
            "decoded_free": float((missed & ~unknown & ~occupied).sum() / n),
            "decoded_occupied": float((missed & occupied).sum() / n)}


def surface_metrics(pred_mesh, pred_points: np.ndarray, gt_mesh, gt_points: np.ndarray,
                    gt_is_floor: np.ndarray, recall_threshold_m: float = RECALL_THRESHOLD_M,
                    map_prob: np.ndarray | None = None, tau_occ: float | None = None) -> dict:
    """Accuracy, completeness, recall and recall without floor.

    pred_mesh / gt_mesh: (vertices [V,3], faces [F,3]). pred_points [P,3]: samples of the
    predicted mesh; gt_points [M,3]: ground-truth samples trimmed to the observed area, with
    gt_is_floor [M] bool marking the floor. accuracy_m = mean distance from pred samples to the GT
    surface; completeness_m = mean distance from GT samples to the predicted surface; recall =
    fraction of GT samples within recall_threshold_m of the predicted surface. An empty prediction
    gives accuracy/completeness None and recall 0. With map_prob [M] (the map's P_occ at the GT
    samples) and tau_occ, ``recall_loss`` says where the misses lie (see recall_loss).
    """
    if len(gt_points) == 0 or len(gt_mesh[1]) == 0:
        raise ValueError("ground truth has no surface samples: nothing to evaluate against")
    gt_is_floor = np.asarray(gt_is_floor, dtype=bool)
    if gt_is_floor.shape != (len(gt_points),):
        raise ValueError(f"gt_is_floor must have shape ({len(gt_points)},), got {gt_is_floor.shape}")
    if (map_prob is None) != (tau_occ is None):
        raise ValueError("map_prob and tau_occ go together")
    loss = {}
    if len(pred_points) == 0:
        if map_prob is not None:
            loss["recall_loss"] = recall_loss(np.ones(len(gt_points), bool), map_prob, tau_occ)
        return {"accuracy_m": None, "completeness_m": None, "recall": 0.0, "recall_no_floor": 0.0,
                "n_pred_samples": 0, "n_gt_samples": int(len(gt_points)), **loss}
    acc = surface_distance(pred_points, *gt_mesh)
    comp = surface_distance(gt_points, *pred_mesh)
    hit = comp < recall_threshold_m
    keep = ~gt_is_floor
    if map_prob is not None:
        loss["recall_loss"] = recall_loss(~hit, map_prob, tau_occ)
    return {
        "accuracy_m": float(acc.mean()),
        "completeness_m": float(comp.mean()),
        "recall": float(hit.mean()),
        "recall_no_floor": float(hit[keep].mean()) if keep.any() else None,
        "n_pred_samples": int(len(pred_points)),
        "n_gt_samples": int(len(gt_points)),
        **loss,
    }
