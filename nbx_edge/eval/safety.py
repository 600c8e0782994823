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


def free_points_near_surfaces(seq: EvalSequence, n: int, offset_range_m, rng, depth_max_m: float = 3.0) -> np.ndarray:
    """n world points [n,3] on clean camera rays, offset_range_m in front of the measured surface."""
    out = []
    per_frame = max(1, int(np.ceil(n / len(seq))))
    for k in rng.permutation(len(seq)):
        p = camera_points(seq.depth_mm[k], seq.intrinsics, stride=2, depth_max_m=depth_max_m)
        if len(p) == 0:
            continue
        p = p[rng.choice(len(p), size=min(per_frame, len(p)), replace=False)]
        r = np.linalg.norm(p, axis=1)
        back = np.minimum(rng.uniform(*offset_range_m, size=len(p)), 0.9 * r)
        p = p * ((r - back) / r)[:, None]
        T = seq.T_world_cam[k]
        out.append(p @ T[:3, :3].T + T[:3, 3])
    if not out:
        raise ValueError(f"{seq.name}: no valid depth pixels to place planner segments")
    pts = np.concatenate(out)
    return pts[rng.permutation(len(pts))[:n]]


def make_segments(seq: EvalSequence, ground_truth, config: SafetyConfig = SafetyConfig()) -> dict:
    """{radius_m: segments [n_segments,2,3]} (see the module docstring); fixed by config.seed."""
    rng = np.random.default_rng(config.seed)
    pool = free_points_near_surfaces(seq, 6 * config.n_segments, config.surface_offset_range_m, rng)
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
