"""Planner safety: do a map's `is_free_batch` answers match the ground truth on random segments?

Segments join two points of *observed free space near surfaces*: points on clean camera rays of
the sequence, 0.05-1.0 m in front of the measured surface (pixels and frames drawn at random),
paired so that their distance is 0.5-3 m. For radius r (0, 0.2, 0.4 m by default) both endpoints
are clear of the GT surface by more than r + 2 cm (queries a planner would make: from a safe
position to a safe waypoint); each radius has its own n_segments segments. A segment collides in the
ground truth at radius r if its GT clearance (smallest distance to the surface, <= 0 when it
crosses it) is <= r. Rates (unknown space counts as blocked, the runtime's default):
false_free_rate = P(declared free | collides), false_blocked_rate = P(declared blocked | free).
The harness also reports both rates with unknown_is_free=True, which separates map coverage
(unobserved space) from map errors.

Two figures of what the map claims about space its rays never reached, and of thin obstacles:
``hidden_segments`` (0.1 m segments behind measured surfaces that no frame saw as free; the share a
map answers free at radius 0 should be 0: unknown is not free) and ``thin_pieces`` (simulated poles,
cables and wires thinner than 5 cm, in 10 cm pieces; the share of their length a map blocks at radius
0, counting only what it knows to be occupied: unknown_is_free=True).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nbx_edge.eval.sequences import EvalSequence, camera_points


@dataclass(frozen=True)
class SafetyConfig:
    n_segments: int = 2000
    radii_m: tuple = (0.0, 0.2, 0.4)
    length_range_m: tuple = (0.5, 3.0)
    surface_offset_range_m: tuple = (0.05, 1.0)
    endpoint_clearance_m: float = 0.02
    seed: int = 0


def points_on_camera_rays(seq: EvalSequence, n: int, offset_range_m, rng, behind: bool = False,
                          depth_max_m: float = 3.0) -> np.ndarray:
    """n world points [n,3] on clean camera rays (frames and pixels drawn at random), offset_range_m in
    front of the measured surface (at most 0.9 of the range), or behind it."""
    out = []
    per_frame = max(1, int(np.ceil(n / len(seq))))
    for k in rng.permutation(len(seq)):
        p = camera_points(seq.depth_mm[k], seq.intrinsics, stride=2, depth_max_m=depth_max_m)
        if len(p) == 0:
            continue
        p = p[rng.choice(len(p), size=min(per_frame, len(p)), replace=False)]
        r = np.linalg.norm(p, axis=1)
        off = rng.uniform(*offset_range_m, size=len(p))
        p = p * (((r + off) if behind else (r - np.minimum(off, 0.9 * r))) / r)[:, None]
        T = seq.T_world_cam[k]
        out.append(p @ T[:3, :3].T + T[:3, 3])
    if not out:
        raise ValueError(f"{seq.name}: no valid depth pixels to place planner segments")
    pts = np.concatenate(out)
    return pts[rng.permutation(len(pts))[:n]]


def make_segments(seq: EvalSequence, ground_truth, config: SafetyConfig = SafetyConfig()) -> dict:
    """{radius_m: segments [n_segments,2,3]} (see the module docstring); fixed by config.seed."""
    rng = np.random.default_rng(config.seed)
    pool = points_on_camera_rays(seq, 6 * config.n_segments, config.surface_offset_range_m, rng)
    pool_clear = ground_truth.clearance(np.repeat(pool[:, None], 2, axis=1))
    lo, hi = config.length_range_m
    out = {}
    for r in config.radii_m:
        cand = pool[pool_clear > r + config.endpoint_clearance_m]
        segs, got = [], 0
        for _ in range(50):
            if len(cand) < 2:
                break
            i = rng.integers(len(cand), size=8 * config.n_segments)
            j = rng.integers(len(cand), size=8 * config.n_segments)
            d = np.linalg.norm(cand[i] - cand[j], axis=1)
            ok = (d >= lo) & (d <= hi)
            segs.append(np.stack([cand[i[ok]], cand[j[ok]]], axis=1))
            got += int(ok.sum())
            if got >= config.n_segments:
                break
        if got < config.n_segments:
            raise ValueError(f"{seq.name}: found only {got} segments of {lo}-{hi} m between observed free "
                             f"points with {r} m clearance (need {config.n_segments})")
        out[float(r)] = np.concatenate(segs)[: config.n_segments]
    return out


def safety_rates(declared_free: dict, clearance: dict) -> dict:
    """Rates from declared_free {radius_m: bool [N]} and GT clearance {radius_m: [N]} (m).

    Returns {"false_free_rate", "false_blocked_rate" (pooled over radii), "by_radius": {r: {...}}}.
    A rate is None when its denominator is empty.
    """
    by_radius = {}
    ff = fb = n_col = n_free = 0
    for r, free in sorted(declared_free.items()):
        free = np.asarray(free, dtype=bool)
        collides = clearance[r] <= r
        a, b = int(np.sum(free & collides)), int(np.sum(~free & ~collides))
        c, f = int(collides.sum()), int((~collides).sum())
        by_radius[f"{r:g}"] = {"false_free_rate": a / c if c else None, "false_blocked_rate": b / f if f else None,
                               "n_collide": c, "n_free": f, "declared_free": int(free.sum())}
        ff, fb, n_col, n_free = ff + a, fb + b, n_col + c, n_free + f
    return {"false_free_rate": ff / n_col if n_col else None,
            "false_blocked_rate": fb / n_free if n_free else None, "by_radius": by_radius}


THIN_MAX_DIAMETER_M = 0.05
THIN_PIECE_M = 0.1


def thin_pieces(seq: EvalSequence, depth_max_m: float = 3.0):
    """(pieces [K,2,3] world axis segments, lengths [K] m) of the THIN_PIECE_M pieces of every simulated
    primitive thinner than THIN_MAX_DIAMETER_M (poles, cables, wires, legs, stems) that the clean frames
    saw: a return within the primitive's radius + 1 cm of the piece's axis. None for a real sequence."""
    from scipy.spatial import cKDTree

    if seq.scene is None:
        return None
    segs, radius = [], []
    for t in seq.scene.thin_structures:
        if t.diameter_m >= THIN_MAX_DIAMETER_M:
            continue
        a, b = np.asarray(t.a, np.float64), np.asarray(t.b, np.float64)
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / THIN_PIECE_M)))
        u = np.arange(k + 1) / k
        ends = a + u[:, None] * (b - a)
        segs += [np.stack([ends[:-1], ends[1:]], 1)]
        radius += [np.full(k, 0.5 * t.diameter_m)]
    if not segs:
        return np.zeros((0, 2, 3)), np.zeros(0)
    segs, radius = np.concatenate(segs), np.concatenate(radius)
    lengths = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
    per = np.maximum(2, np.ceil(lengths / 0.005).astype(int) + 1)     # axis samples every <= 5 mm
    owner = np.repeat(np.arange(len(segs)), per)
    u = np.concatenate([np.linspace(0.0, 1.0, m) for m in per])
    tree = cKDTree(segs[owner, 0] + u[:, None] * (segs[owner, 1] - segs[owner, 0]))
    seen = np.zeros(len(segs), bool)
    reach = float(radius.max()) + 0.0125
    for k in range(len(seq)):
        p = camera_points(seq.depth_mm[k], seq.intrinsics, stride=2, depth_max_m=depth_max_m)
        T = seq.T_world_cam[k]
        d, j = tree.query(p @ T[:3, :3].T + T[:3, 3], distance_upper_bound=reach)
        hit = np.isfinite(d)
        hit[hit] = d[hit] <= radius[owner[j[hit]]] + 0.0125
        seen[owner[j[hit]]] = True
    return segs[seen], lengths[seen]


def thin_blocked_share(blocked: np.ndarray, lengths: np.ndarray) -> float | None:
    """Share of the thin pieces' length (lengths [K]) whose piece a map blocks (blocked [K] bool)."""
    total = float(np.sum(lengths))
    return float(np.sum(lengths[np.asarray(blocked, bool)]) / total) if total > 0 else None


def observed_free(seq: EvalSequence, points: np.ndarray, margin_m: float = 0.02, depth_max_m: float = 3.0):
    """[N] bool: some clean frame saw the world point [N,3] as free space (it projects onto a valid
    pixel whose measured depth lies more than margin_m beyond it)."""
    K = seq.intrinsics
    out = np.zeros(len(points), bool)
    for k in range(len(seq)):
        T = np.linalg.inv(seq.T_world_cam[k])
        pc = points @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        ok = z > 1e-3
        u = np.full(len(points), -1)
        v = np.full(len(points), -1)
        u[ok] = np.round(K.fx * pc[ok, 0] / z[ok] + K.cx).astype(int)
        v[ok] = np.round(K.fy * pc[ok, 1] / z[ok] + K.cy).astype(int)
        ok &= (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        zi = np.zeros(len(points))
        zi[ok] = seq.depth_mm[k][v[ok], u[ok]] / 1000.0
        out |= ok & (zi > 0) & (zi < depth_max_m) & (zi > z + margin_m)
    return out


def hidden_segments(seq: EvalSequence, n: int, rng, behind_range_m=(0.3, 0.8), length_m: float = 0.1,
                    depth_max_m: float = 3.0) -> np.ndarray:
    """n segments [<=n,2,3] (world) in space no clean ray reached: length_m long, starting
    behind_range_m behind a measured surface along a camera ray (behind walls, under floors, inside
    solids), with start, middle and end all unobserved (observed_free false)."""
    out, got = [], 0
    for _ in range(20):
        a = points_on_camera_rays(seq, 4 * n, behind_range_m, rng, behind=True, depth_max_m=depth_max_m)
        d = rng.normal(size=a.shape)
        b = a + length_m * d / np.linalg.norm(d, axis=1, keepdims=True)
        keep = ~(observed_free(seq, a) | observed_free(seq, b) | observed_free(seq, 0.5 * (a + b)))
        out.append(np.stack([a[keep], b[keep]], 1))
        got += int(keep.sum())
        if got >= n:
            break
    return np.concatenate(out)[:n]
