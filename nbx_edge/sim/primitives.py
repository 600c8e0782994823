"""Solid primitives of the simulated worlds and their numba kernels (world frame, metres).

A scene is a union of solids, packed into two arrays so numba kernels can loop over them:

- ``kinds`` int64 [P]: BOX, CYLINDER, CAPSULE or SPHERE.
- ``params`` float64 [P, 16], by kind:
    BOX: center [0:3], half extents [3:6], rotation R row-major [6:15] (local -> world; R's
        columns are the box axes in the world frame).
    CYLINDER (flat caps), CAPSULE (round caps): axis end points a [0:3], b [3:6], radius [6].
    SPHERE: center [0:3], radius [6].

Kernels per primitive: signed distance (exact, negative inside), strict point-in-solid, ray
intersection (first entry t > 0 along o + t d, with d not necessarily unit) and outward normal
at a surface point. Batch kernels over the union prune with per-primitive world AABBs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

BOX, CYLINDER, CAPSULE, SPHERE = 0, 1, 2, 3
KIND_NAMES = ("box", "cylinder", "capsule", "sphere")
N_PARAMS = 16
NO_HIT = np.inf


def yaw_rotation(yaw_rad: float) -> np.ndarray:
    """Rotation [3,3] about world z (ENU up) by yaw, counter-clockwise seen from above."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box(center, half_extents, yaw_rad: float = 0.0) -> tuple[int, np.ndarray]:
    """A box (axis-aligned for yaw 0, else rotated about z): (kind, params [16])."""
    h = np.asarray(half_extents, dtype=np.float64)
    if h.shape != (3,) or np.any(h <= 0):
        raise ValueError(f"box half extents must be 3 positive numbers, got {half_extents}")
    p = np.zeros(N_PARAMS)
    p[0:3] = center
    p[3:6] = h
    p[6:15] = yaw_rotation(yaw_rad).ravel()
    return BOX, p


def _segment(kind: int, a, b, radius: float) -> tuple[int, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if not radius > 0:
        raise ValueError(f"{KIND_NAMES[kind]} radius must be positive, got {radius}")
    if kind == CYLINDER and np.linalg.norm(b - a) <= 0:
        raise ValueError("cylinder end points must differ")
    p = np.zeros(N_PARAMS)
    p[0:3] = a
    p[3:6] = b
    p[6] = radius
    return kind, p


def cylinder(a, b, radius: float) -> tuple[int, np.ndarray]:
    """A flat-capped cylinder along the segment a -> b (any direction): (kind, params [16])."""
    return _segment(CYLINDER, a, b, radius)


def capsule(a, b, radius: float) -> tuple[int, np.ndarray]:
    """A capsule (segment a -> b swept by a sphere of the radius): (kind, params [16])."""
    return _segment(CAPSULE, a, b, radius)


def sphere(center, radius: float) -> tuple[int, np.ndarray]:
    """A sphere: (kind, params [16])."""
    if not radius > 0:
        raise ValueError(f"sphere radius must be positive, got {radius}")
    p = np.zeros(N_PARAMS)
    p[0:3] = center
    p[6] = radius
    return SPHERE, p


def _segment_frame(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation [3,3] whose third column is the unit direction a -> b (z if a == b)."""
    d = b - a
    n = np.linalg.norm(d)
    z = d / n if n > 0 else np.array([0.0, 0.0, 1.0])
    # x = helper x z with helper = e_x (or e_y when z is near e_x), then y = z x x
    if abs(z[0]) < 0.9:
        x = np.array([0.0, -z[2], z[1]])
    else:
        x = np.array([z[2], 0.0, -z[0]])
    x /= math.sqrt(x @ x)
    y = np.array([z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]])
    return np.stack([x, y, z], axis=1)


def oriented_bounds(kinds: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Tight oriented bounding boxes [P, 15]: center [0:3], half extents [3:6], R row-major [6:15]."""
    out = np.zeros((len(kinds), 15))
    for i, (k, p) in enumerate(zip(kinds, params)):
        if k == BOX:
            out[i] = p[:15]
            continue
        a, b, r = p[0:3], p[3:6], p[6]
        if k == SPHERE:
            b = a
        R = _segment_frame(a, b)
        half_len = 0.5 * np.linalg.norm(b - a) + (0.0 if k == CYLINDER else r)
        out[i, 0:3] = 0.5 * (a + b)
        out[i, 3:6] = (r, r, half_len)
        out[i, 6:15] = R.ravel()
    return out


def world_aabbs(obbs: np.ndarray) -> np.ndarray:
    """Axis-aligned bounds [P, 6] (lo xyz, hi xyz) of oriented boxes [P, 15]."""
    R = obbs[:, 6:15].reshape(-1, 3, 3)
    ext = np.einsum("pij,pj->pi", np.abs(R), obbs[:, 3:6])
    return np.concatenate([obbs[:, 0:3] - ext, obbs[:, 0:3] + ext], axis=1)


# ----------------------------------------------------------------------------- numba kernels


@njit(cache=True, inline="always")
def _dot(ax, ay, az, bx, by, bz):
    return ax * bx + ay * by + az * bz


@njit(cache=True)
def prim_sdf(kind, p, x, y, z):
    """Exact signed distance of point (x, y, z) to one primitive (negative inside)."""
    if kind == BOX:
        dx, dy, dz = x - p[0], y - p[1], z - p[2]
        # local = R^T (q - c)
        lx = p[6] * dx + p[9] * dy + p[12] * dz
        ly = p[7] * dx + p[10] * dy + p[13] * dz
        lz = p[8] * dx + p[11] * dy + p[14] * dz
        qx, qy, qz = abs(lx) - p[3], abs(ly) - p[4], abs(lz) - p[5]
        ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
        return math.sqrt(ox * ox + oy * oy + oz * oz) + min(max(qx, max(qy, qz)), 0.0)
    if kind == SPHERE:
        dx, dy, dz = x - p[0], y - p[1], z - p[2]
        return math.sqrt(dx * dx + dy * dy + dz * dz) - p[6]
    bax, bay, baz = p[3] - p[0], p[4] - p[1], p[5] - p[2]
    pax, pay, paz = x - p[0], y - p[1], z - p[2]
    baba = _dot(bax, bay, baz, bax, bay, baz)
    paba = _dot(pax, pay, paz, bax, bay, baz)
    r = p[6]
    if kind == CAPSULE:
        h = 0.0 if baba <= 0.0 else min(max(paba / baba, 0.0), 1.0)
        ex, ey, ez = pax - bax * h, pay - bay * h, paz - baz * h
        return math.sqrt(ex * ex + ey * ey + ez * ez) - r
    # CYLINDER (flat caps): radial and axial distances, combined exactly.
    L = math.sqrt(baba)
    s = paba / L  # axial coordinate in metres from a
    rx, ry, rz = pax - bax * (paba / baba), pay - bay * (paba / baba), paz - baz * (paba / baba)
    dr = math.sqrt(rx * rx + ry * ry + rz * rz) - r
    da = abs(s - 0.5 * L) - 0.5 * L
    if dr < 0.0 and da < 0.0:
        return max(dr, da)
    ox, oy = max(dr, 0.0), max(da, 0.0)
    return math.sqrt(ox * ox + oy * oy)


@njit(cache=True)
def prim_inside(kind, p, x, y, z):
    """Strict point-in-solid test for one primitive (the exact solid, no tolerance)."""
    if kind == BOX:
        dx, dy, dz = x - p[0], y - p[1], z - p[2]
        lx = p[6] * dx + p[9] * dy + p[12] * dz
        ly = p[7] * dx + p[10] * dy + p[13] * dz
        lz = p[8] * dx + p[11] * dy + p[14] * dz
        return abs(lx) < p[3] and abs(ly) < p[4] and abs(lz) < p[5]
    if kind == SPHERE:
        dx, dy, dz = x - p[0], y - p[1], z - p[2]
        return dx * dx + dy * dy + dz * dz < p[6] * p[6]
    bax, bay, baz = p[3] - p[0], p[4] - p[1], p[5] - p[2]
    pax, pay, paz = x - p[0], y - p[1], z - p[2]
    baba = _dot(bax, bay, baz, bax, bay, baz)
    paba = _dot(pax, pay, paz, bax, bay, baz)
    r = p[6]
    if kind == CAPSULE:
        h = 0.0 if baba <= 0.0 else min(max(paba / baba, 0.0), 1.0)
        ex, ey, ez = pax - bax * h, pay - bay * h, paz - baz * h
        return ex * ex + ey * ey + ez * ez < r * r
    if paba <= 0.0 or paba >= baba:
        return False
    t = paba / baba
    rx, ry, rz = pax - bax * t, pay - bay * t, paz - baz * t
    return rx * rx + ry * ry + rz * rz < r * r


@njit(cache=True)
def _sphere_hit(ox, oy, oz, cx, cy, cz, r, dx, dy, dz, dd):
    """First t > 0 where o + t d enters the sphere (c, r), else inf."""
    ocx, ocy, ocz = ox - cx, oy - cy, oz - cz
    b = _dot(ocx, ocy, ocz, dx, dy, dz)
    c = _dot(ocx, ocy, ocz, ocx, ocy, ocz) - r * r
    h = b * b - dd * c
    if h < 0.0 or c < 0.0:
        return NO_HIT
    t = (-b - math.sqrt(h)) / dd
    return t if t > 0.0 else NO_HIT


@njit(cache=True)
def prim_ray(kind, p, ox, oy, oz, dx, dy, dz):
    """First entry t > 0 of the ray o + t d into one primitive (inf when missed or o inside).

    Any d != 0 works; with d = (x/z, y/z, 1) in the camera frame, t is the depth z.
    """
    dd = _dot(dx, dy, dz, dx, dy, dz)
    if kind == BOX:
        qx, qy, qz = ox - p[0], oy - p[1], oz - p[2]
        t_near = -np.inf
        t_far = np.inf
        for ax in range(3):
            lo = p[6 + ax] * qx + p[9 + ax] * qy + p[12 + ax] * qz
            ld = p[6 + ax] * dx + p[9 + ax] * dy + p[12 + ax] * dz
            h = p[3 + ax]
            if ld == 0.0:
                if abs(lo) >= h:
                    return NO_HIT
                continue
            inv = 1.0 / ld
            t1 = (-h - lo) * inv
            t2 = (h - lo) * inv
            if t1 > t2:
                t1, t2 = t2, t1
            t_near = max(t_near, t1)
            t_far = min(t_far, t2)
        if t_near > t_far or t_near <= 0.0:
            return NO_HIT
        return t_near
    if kind == SPHERE:
        return _sphere_hit(ox, oy, oz, p[0], p[1], p[2], p[6], dx, dy, dz, dd)
    bax, bay, baz = p[3] - p[0], p[4] - p[1], p[5] - p[2]
    ocx, ocy, ocz = ox - p[0], oy - p[1], oz - p[2]
    r = p[6]
    baba = _dot(bax, bay, baz, bax, bay, baz)
    bard = _dot(bax, bay, baz, dx, dy, dz)
    baoc = _dot(bax, bay, baz, ocx, ocy, ocz)
    k2 = baba * dd - bard * bard
    k1 = baba * _dot(ocx, ocy, ocz, dx, dy, dz) - baoc * bard
    k0 = baba * _dot(ocx, ocy, ocz, ocx, ocy, ocz) - baoc * baoc - r * r * baba
    if kind == CAPSULE:
        if k2 > 1e-12 * baba * dd:
            h = k1 * k1 - k2 * k0
            if h < 0.0:
                return NO_HIT
            t = (-k1 - math.sqrt(h)) / k2
            y = baoc + t * bard
            if 0.0 < y < baba:
                return t if t > 0.0 else NO_HIT
        t0 = _sphere_hit(ox, oy, oz, p[0], p[1], p[2], r, dx, dy, dz, dd)
        t1 = _sphere_hit(ox, oy, oz, p[3], p[4], p[5], r, dx, dy, dz, dd)
        return min(t0, t1)
    # CYLINDER
    best = NO_HIT
    if k2 > 1e-12 * baba * dd:
        h = k1 * k1 - k2 * k0
        if h < 0.0:
            return NO_HIT
        t = (-k1 - math.sqrt(h)) / k2
        y = baoc + t * bard
        if 0.0 < y < baba and t > 0.0:
            return t
    if bard != 0.0:
        # caps: planes where the axial coordinate is 0 or baba, inside the radius
        for cap in range(2):
            t = (cap * baba - baoc) / bard
            if t <= 0.0 or t >= best:
                continue
            qx, qy, qz = ocx + t * dx, ocy + t * dy, ocz + t * dz
            rx, ry, rz = qx - bax * cap, qy - bay * cap, qz - baz * cap
            if rx * rx + ry * ry + rz * rz < r * r:
                best = t
    return best


@njit(cache=True)
def prim_normal(kind, p, x, y, z):
    """Outward unit normal (nx, ny, nz) of one primitive at a point on (or near) its surface."""
    if kind == BOX:
        dx, dy, dz = x - p[0], y - p[1], z - p[2]
        best_ax = 0
        best_q = -np.inf
        sgn = 1.0
        for ax in range(3):
            l = p[6 + ax] * dx + p[9 + ax] * dy + p[12 + ax] * dz
            q = abs(l) - p[3 + ax]
            if q > best_q:
                best_q = q
                best_ax = ax
                sgn = 1.0 if l >= 0.0 else -1.0
        return sgn * p[6 + best_ax], sgn * p[9 + best_ax], sgn * p[12 + best_ax]
    if kind == SPHERE:
        nx, ny, nz = x - p[0], y - p[1], z - p[2]
    else:
        bax, bay, baz = p[3] - p[0], p[4] - p[1], p[5] - p[2]
        pax, pay, paz = x - p[0], y - p[1], z - p[2]
        baba = _dot(bax, bay, baz, bax, bay, baz)
        t = 0.0 if baba <= 0.0 else _dot(pax, pay, paz, bax, bay, baz) / baba
        if kind == CYLINDER:
            tc = min(max(t, 0.0), 1.0)
            rx, ry, rz = pax - bax * tc, pay - bay * tc, paz - baz * tc
            radial = math.sqrt(rx * rx + ry * ry + rz * rz)
            L = math.sqrt(baba)
            d_cap = min(abs(t), abs(1.0 - t)) * L
            if abs(radial - p[6]) <= d_cap and radial > 0.0:
                return rx / radial, ry / radial, rz / radial
            s = 1.0 if t > 0.5 else -1.0
            return s * bax / L, s * bay / L, s * baz / L
        t = min(max(t, 0.0), 1.0)
        nx, ny, nz = pax - bax * t, pay - bay * t, paz - baz * t
    n = math.sqrt(nx * nx + ny * ny + nz * nz)
    if n == 0.0:
        return 0.0, 0.0, 1.0
    return nx / n, ny / n, nz / n


@njit(cache=True, inline="always")
def _aabb_dist2(box, x, y, z):
    ex = max(box[0] - x, 0.0, x - box[3])
    ey = max(box[1] - y, 0.0, y - box[4])
    ez = max(box[2] - z, 0.0, z - box[5])
    return ex * ex + ey * ey + ez * ez


@njit(cache=True, inline="always")
def _point_sdf(kinds, params, aabbs, x, y, z, skip):
    """Union SDF at one point, ignoring primitive skip (-1: none). A primitive is skipped when
    its AABB is farther than the best distance so far (or the point is already inside)."""
    best = np.inf
    for j in range(kinds.shape[0]):
        if j == skip:
            continue
        d2 = _aabb_dist2(aabbs[j], x, y, z)
        if d2 > 0.0 and (best <= 0.0 or d2 >= best * best):
            continue
        d = prim_sdf(kinds[j], params[j], x, y, z)
        if d < best:
            best = d
    return best


@njit(cache=True, inline="always")
def _point_inside(kinds, params, aabbs, x, y, z):
    for j in range(kinds.shape[0]):
        b = aabbs[j]
        if x < b[0] or y < b[1] or z < b[2] or x > b[3] or y > b[4] or z > b[5]:
            continue
        if prim_inside(kinds[j], params[j], x, y, z):
            return True
    return False


@njit(cache=True, parallel=True)
def _union_sdf_parallel(kinds, params, aabbs, points):
    out = np.empty(points.shape[0])
    for i in prange(points.shape[0]):
        out[i] = _point_sdf(kinds, params, aabbs, points[i, 0], points[i, 1], points[i, 2], -1)
    return out


@njit(cache=True)
def _union_sdf_serial(kinds, params, aabbs, points):
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        out[i] = _point_sdf(kinds, params, aabbs, points[i, 0], points[i, 1], points[i, 2], -1)
    return out


@njit(cache=True, parallel=True)
def _union_inside_parallel(kinds, params, aabbs, points):
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for i in prange(points.shape[0]):
        out[i] = _point_inside(kinds, params, aabbs, points[i, 0], points[i, 1], points[i, 2])
    return out


@njit(cache=True)
def _union_inside_serial(kinds, params, aabbs, points):
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for i in range(points.shape[0]):
        out[i] = _point_inside(kinds, params, aabbs, points[i, 0], points[i, 1], points[i, 2])
    return out


_PARALLEL_MIN_POINTS = 4096  # below this, threading costs more than it saves


def union_sdf(kinds, params, aabbs, points) -> np.ndarray:
    """Signed distance [N] of points [N,3] to the union of primitives: exact outside; inside,
    minus the largest penetration depth into one primitive (exact sign, zero set exact)."""
    f = _union_sdf_parallel if len(points) >= _PARALLEL_MIN_POINTS else _union_sdf_serial
    return f(kinds, params, aabbs, points)


def union_inside(kinds, params, aabbs, points) -> np.ndarray:
    """Strict point-in-solid [N] bool for points [N,3] against the union of primitives."""
    f = _union_inside_parallel if len(points) >= _PARALLEL_MIN_POINTS else _union_inside_serial
    return f(kinds, params, aabbs, points)


@njit(cache=True, parallel=True)
def union_sdf_excluding(kinds, params, aabbs, points, owner):
    """Like union_sdf, but point i ignores primitive owner[i] (mesh clean-up: is a face of
    one primitive covered by another?)."""
    out = np.empty(points.shape[0])
    for i in prange(points.shape[0]):
        out[i] = _point_sdf(kinds, params, aabbs, points[i, 0], points[i, 1], points[i, 2], owner[i])
    return out


@njit(cache=True, inline="always")
def _ray_aabb(box, ox, oy, oz, dx, dy, dz, t_max):
    """Entry t (>= 0) of the ray into an AABB (lo xyz, hi xyz), inf when missed before t_max."""
    t0, t1 = 0.0, t_max
    for a in range(3):
        o = ox if a == 0 else oy if a == 1 else oz
        d = dx if a == 0 else dy if a == 1 else dz
        lo, hi = box[a], box[3 + a]
        if d == 0.0:
            if o < lo or o > hi:
                return np.inf
            continue
        ta, tb = (lo - o) / d, (hi - o) / d
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return np.inf
    return t0


@njit(cache=True, parallel=True)
def union_first_hit(kinds, params, aabbs, origins, directions, t_max):
    """First hit t [N] of rays origins + t directions ([N,3] each; t in units of |direction|)
    with the union of primitives, inf when nothing is hit before t_max (or the origin is inside)."""
    n = origins.shape[0]
    out = np.full(n, np.inf)
    for i in prange(n):
        ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
        dx, dy, dz = directions[i, 0], directions[i, 1], directions[i, 2]
        best = t_max
        for j in range(kinds.shape[0]):
            if _ray_aabb(aabbs[j], ox, oy, oz, dx, dy, dz, best) >= best:
                continue
            t = prim_ray(kinds[j], params[j], ox, oy, oz, dx, dy, dz)
            if t < best:
                best = t
        if best < t_max:
            out[i] = best
    return out
