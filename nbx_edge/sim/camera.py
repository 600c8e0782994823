"""Virtual pinhole depth camera: ray casting against a scene's primitives (numba).

Pixel (u, v) looks along d = ((u - cx)/fx, (v - cy)/fy, 1) in the camera optical frame
(x right, y down, z forward), so a hit at t along d has depth z = t, which back-projects
with the usual x = (u - cx) z / fx. Acceleration: each primitive's oriented bounding box is
clipped to the near plane and projected; its screen rectangle bins it into 16x16 pixel
tiles, front to back by its nearest depth, and a pixel stops testing once the next
primitive cannot be nearer than its current hit.

Sensor model (render): depth noise with sigma = sigma_base_m + sigma_quad_per_m * z^2,
disparity quantisation (structured-light sub-pixel steps), millimetre quantisation, dropouts at
grazing incidence, random dropouts, no return below depth_min_m or beyond depth_max_m (0).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from nbx_edge.intrinsics import PRIMESENSE, Intrinsics
from nbx_edge.sim.primitives import BOX, CAPSULE, SPHERE, prim_normal

_Z_NEAR_M = 1e-3
_FAST = {"nsz", "arcp", "contract", "afn"}  # no nnan/ninf: the kernels use inf as "no hit"
_BOX_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
_BOX_EDGES = np.array([[i, j] for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1], dtype=np.int64)


@njit(cache=True, inline="always")
def _move_point(R, t, src, dst):
    """dst[0:3] = R src[0:3] + t (no BLAS: numba's matmul would need SciPy)."""
    for a in range(3):
        dst[a] = R[a, 0] * src[0] + R[a, 1] * src[1] + R[a, 2] * src[2] + t[a]


@njit(cache=True, inline="always")
def _move_rotation(R, src, dst):
    """dst[0:9] = (R @ src[0:9].reshape(3, 3)).ravel(), row-major."""
    for a in range(3):
        for b in range(3):
            dst[3 * a + b] = R[a, 0] * src[b] + R[a, 1] * src[3 + b] + R[a, 2] * src[6 + b]


@njit(cache=True)
def _to_camera(kinds, params, obbs, R, t):
    """Primitive params and OBBs [P,15] moved into the camera frame (x_cam = R x + t)."""
    P = kinds.shape[0]
    pc = params.copy()
    oc = obbs.copy()
    for i in range(P):
        _move_point(R, t, params[i, 0:3], pc[i, 0:3])
        if kinds[i] == BOX:
            _move_rotation(R, params[i, 6:15], pc[i, 6:15])
        elif kinds[i] != SPHERE:
            _move_point(R, t, params[i, 3:6], pc[i, 3:6])
        _move_point(R, t, obbs[i, 0:3], oc[i, 0:3])
        _move_rotation(R, obbs[i, 6:15], oc[i, 6:15])
    return pc, oc


@njit(cache=True)
def _screen_bounds(obbs_cam, corners, edges, fx, fy, cx, cy, W, H):
    """Per primitive: pixel rectangle (u0, v0, u1, v1) of its near-clipped OBB and nearest
    depth; near = inf when it is behind the camera or off screen."""
    P = obbs_cam.shape[0]
    rect = np.zeros((P, 4))
    near = np.full(P, np.inf)
    pts = np.empty((8, 3))
    for i in range(P):
        c = obbs_cam[i, 0:3]
        h = obbs_cam[i, 3:6]
        R = obbs_cam[i, 6:15].reshape(3, 3)
        zmin = np.inf
        for k in range(8):
            for a in range(3):
                pts[k, a] = c[a] + R[a, 0] * corners[k, 0] * h[0] + R[a, 1] * corners[k, 1] * h[1] + R[a, 2] * corners[k, 2] * h[2]
            zmin = min(zmin, pts[k, 2])
        u0, v0, u1, v1 = np.inf, np.inf, -np.inf, -np.inf
        n_front = 0
        for k in range(8):
            z = pts[k, 2]
            if z >= _Z_NEAR_M:
                n_front += 1
                u, v = fx * pts[k, 0] / z + cx, fy * pts[k, 1] / z + cy
                u0, u1, v0, v1 = min(u0, u), max(u1, u), min(v0, v), max(v1, v)
        if n_front == 0:
            continue
        if n_front < 8:
            for e in range(edges.shape[0]):
                za, zb = pts[edges[e, 0], 2], pts[edges[e, 1], 2]
                if (za < _Z_NEAR_M) != (zb < _Z_NEAR_M):
                    s = (_Z_NEAR_M - za) / (zb - za)
                    x = pts[edges[e, 0], 0] + s * (pts[edges[e, 1], 0] - pts[edges[e, 0], 0])
                    y = pts[edges[e, 0], 1] + s * (pts[edges[e, 1], 1] - pts[edges[e, 0], 1])
                    u, v = fx * x / _Z_NEAR_M + cx, fy * y / _Z_NEAR_M + cy
                    u0, u1, v0, v1 = min(u0, u), max(u1, u), min(v0, v), max(v1, v)
        if u1 < 0.0 or v1 < 0.0 or u0 > W - 1 or v0 > H - 1:
            continue
        rect[i, 0], rect[i, 1], rect[i, 2], rect[i, 3] = u0, v0, u1, v1
        near[i] = max(zmin, _Z_NEAR_M)
    return rect, near


@njit(cache=True)
def _bin_tiles(rect, near, W, H, tile):
    """Tile lists in CSR form (start [T+1], items), each front to back by nearest depth."""
    tw, th = (W + tile - 1) // tile, (H + tile - 1) // tile
    order = np.argsort(near)
    counts = np.zeros(tw * th + 1, dtype=np.int64)
    ranges = np.zeros((rect.shape[0], 4), dtype=np.int64)
    for i in order:
        if near[i] == np.inf:
            break
        x0 = int(max(rect[i, 0], 0.0)) // tile
        y0 = int(max(rect[i, 1], 0.0)) // tile
        x1 = int(min(rect[i, 2], W - 1.0)) // tile
        y1 = int(min(rect[i, 3], H - 1.0)) // tile
        ranges[i, 0], ranges[i, 1], ranges[i, 2], ranges[i, 3] = x0, y0, x1, y1
        for ty in range(y0, y1 + 1):
            for tx in range(x0, x1 + 1):
                counts[ty * tw + tx + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    items = np.empty(start[-1], dtype=np.int64)
    for i in order:
        if near[i] == np.inf:
            break
        for ty in range(ranges[i, 1], ranges[i, 3] + 1):
            for tx in range(ranges[i, 0], ranges[i, 2] + 1):
                k = ty * tw + tx
                items[fill[k]] = i
                fill[k] += 1
    return start, items


N_COEF = 20


@njit(cache=True)
def _ray_coefficients(kinds, pc):
    """Per-primitive constants [P, N_COEF] of the ray tests for rays from the camera origin
    (camera frame), so that a test costs a few multiply-adds per pixel."""
    P = kinds.shape[0]
    co = np.zeros((P, N_COEF))
    for i in range(P):
        p = pc[i]
        if kinds[i] == BOX:
            for a in range(3):
                # box axis a in camera coordinates: column a of R
                ax, ay, az = p[6 + a], p[9 + a], p[12 + a]
                co[i, 3 * a], co[i, 3 * a + 1], co[i, 3 * a + 2] = ax, ay, az
                co[i, 9 + a] = -(ax * p[0] + ay * p[1] + az * p[2])  # local origin
                co[i, 12 + a] = p[3 + a]
        elif kinds[i] == SPHERE:
            co[i, 0:3] = p[0:3]
            co[i, 3] = p[0] * p[0] + p[1] * p[1] + p[2] * p[2] - p[6] * p[6]
        else:
            a, b, r = p[0:3], p[3:6], p[6]
            ba = b - a
            baba = ba[0] * ba[0] + ba[1] * ba[1] + ba[2] * ba[2]
            baoc = -(ba[0] * a[0] + ba[1] * a[1] + ba[2] * a[2])
            ococ = a[0] * a[0] + a[1] * a[1] + a[2] * a[2]
            co[i, 0:3] = a
            co[i, 3:6] = b
            co[i, 6:9] = ba
            co[i, 9] = baba
            co[i, 10] = baoc
            co[i, 11] = baba * ococ - baoc * baoc - r * r * baba
            co[i, 12] = r * r
            co[i, 13] = ococ - r * r
            co[i, 14] = b[0] * b[0] + b[1] * b[1] + b[2] * b[2] - r * r
    return co


@njit(cache=True, inline="always", fastmath=_FAST)
def _sphere_t(cx, cy, cz, c2, dx, dy, dz, dd):
    """Entry t of the ray t d (from the origin) into a sphere with |c|^2 - r^2 = c2."""
    if c2 <= 0.0:
        return np.inf
    b = -(cx * dx + cy * dy + cz * dz)
    h = b * b - dd * c2
    if h < 0.0:
        return np.inf
    t = (-b - math.sqrt(h)) / dd
    return t if t > 0.0 else np.inf


@njit(cache=True, inline="always", fastmath=_FAST)
def _ray_t(kind, co, dx, dy, dd):
    """Entry depth t of the ray t (dx, dy, 1) from the camera origin into one primitive."""
    if kind == BOX:
        t_near = -np.inf
        t_far = np.inf
        for a in range(3):
            ld = co[3 * a] * dx + co[3 * a + 1] * dy + co[3 * a + 2]
            lo = co[9 + a]
            h = co[12 + a]
            if ld == 0.0:
                if abs(lo) >= h:
                    return np.inf
                continue
            inv = 1.0 / ld
            t1 = (-h - lo) * inv
            t2 = (h - lo) * inv
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > t_near:
                t_near = t1
            if t2 < t_far:
                t_far = t2
            if t_near > t_far:
                return np.inf
        return t_near if t_near > 0.0 else np.inf
    if kind == SPHERE:
        return _sphere_t(co[0], co[1], co[2], co[3], dx, dy, 1.0, dd)
    bard = co[6] * dx + co[7] * dy + co[8]
    baba, baoc = co[9], co[10]
    k2 = baba * dd - bard * bard
    k1 = -baba * (co[0] * dx + co[1] * dy + co[2]) - baoc * bard
    if k2 > 1e-12 * baba * dd:
        h = k1 * k1 - k2 * co[11]
        if h < 0.0:
            return np.inf
        t = (-k1 - math.sqrt(h)) / k2
        y = baoc + t * bard
        if 0.0 < y < baba:
            return t if t > 0.0 else np.inf
    if kind == CAPSULE:
        return min(_sphere_t(co[0], co[1], co[2], co[13], dx, dy, 1.0, dd), _sphere_t(co[3], co[4], co[5], co[14], dx, dy, 1.0, dd))
    # flat caps of a cylinder: planes at axial coordinate 0 and baba
    best = np.inf
    if bard != 0.0:
        for cap in range(2):
            t = (cap * baba - baoc) / bard
            if t <= 0.0 or t >= best:
                continue
            ex = t * dx - co[0] - cap * co[6]
            ey = t * dy - co[1] - cap * co[7]
            ez = t - co[2] - cap * co[8]
            if ex * ex + ey * ey + ez * ez < co[12]:
                best = t
    return best


@njit(cache=True, inline="always", fastmath=_FAST)
def _cos_incidence(kind, co, p, t, dx, dy, dd):
    """|cos| of the angle between the ray (dx, dy, 1) and the surface normal at its hit t."""
    if kind == BOX:
        best_q = -np.inf
        best_ld = 0.0
        for a in range(3):
            ld = co[3 * a] * dx + co[3 * a + 1] * dy + co[3 * a + 2]
            q = abs(co[9 + a] + t * ld) - co[12 + a]
            if q > best_q:
                best_q = q
                best_ld = ld
        return abs(best_ld) / math.sqrt(dd)
    nx, ny, nz = prim_normal(kind, p, t * dx, t * dy, t)
    return abs(nx * dx + ny * dy + nz) / math.sqrt(dd)


@njit(cache=True, inline="always", fastmath=_FAST)
def _cast_tile(k, kinds, co, near, start, items, fx, fy, cx, cy, W, H, tile, depth, hit):
    """Cast the rays of tile k: depth z (0 = miss) and the index of the primitive hit (-1)."""
    tw = (W + tile - 1) // tile
    ty, tx = k // tw, k % tw
    s, e = start[k], start[k + 1]
    if s == e:
        return
    for v in range(ty * tile, min((ty + 1) * tile, H)):
        dy = (v - cy) / fy
        for u in range(tx * tile, min((tx + 1) * tile, W)):
            dx = (u - cx) / fx
            dd = dx * dx + dy * dy + 1.0
            best = np.inf
            best_j = -1
            for m in range(s, e):
                j = items[m]
                if near[j] >= best:
                    break
                t = _ray_t(kinds[j], co[j], dx, dy, dd)
                if t < best:
                    best = t
                    best_j = j
            if best_j >= 0:
                depth[v, u] = best
                hit[v, u] = best_j


@njit(cache=True, parallel=True, fastmath=_FAST)
def _cast_parallel(kinds, co, near, start, items, fx, fy, cx, cy, W, H, tile):
    depth = np.zeros((H, W), dtype=np.float32)
    hit = np.full((H, W), -1, dtype=np.int32)
    for k in prange(((W + tile - 1) // tile) * ((H + tile - 1) // tile)):
        _cast_tile(k, kinds, co, near, start, items, fx, fy, cx, cy, W, H, tile, depth, hit)
    return depth, hit


@njit(cache=True, fastmath=_FAST)
def _cast_serial(kinds, co, near, start, items, fx, fy, cx, cy, W, H, tile):
    depth = np.zeros((H, W), dtype=np.float32)
    hit = np.full((H, W), -1, dtype=np.int32)
    for k in range(((W + tile - 1) // tile) * ((H + tile - 1) // tile)):
        _cast_tile(k, kinds, co, near, start, items, fx, fy, cx, cy, W, H, tile, depth, hit)
    return depth, hit


@njit(cache=True, inline="always")
def _sensor_row(v, kinds, co, params_cam, depth, hit, normal, uniform, fx, fy, cx, cy, model, out):
    """Sensor model for image row v: exact depth -> uint16 mm (see the module docstring).
    model = (depth_min_m, depth_max_m, sigma_base_m, sigma_quad_per_m, fb_px_m,
    disparity_step_px, cos_grazing_start, cos_grazing_max, dropout_prob)."""
    depth_min_m, depth_max_m, sigma_base_m, sigma_quad_per_m = model[0], model[1], model[2], model[3]
    fb_px_m, disparity_step_px, cos_start, cos_max, dropout_prob = model[4], model[5], model[6], model[7], model[8]
    W = depth.shape[1]
    dy = (v - cy) / fy
    for u in range(W):
        j = hit[v, u]
        if j < 0:
            continue
        z = np.float64(depth[v, u])
        dx = (u - cx) / fx
        c = _cos_incidence(kinds[j], co[j], params_cam[j], z, dx, dy, dx * dx + dy * dy + 1.0)
        if c < cos_max:
            continue
        p_keep = 1.0 - dropout_prob
        if c < cos_start:
            p_keep *= (c - cos_max) / (cos_start - cos_max)
        if uniform[v, u] >= p_keep:
            continue
        z = z + normal[v, u] * (sigma_base_m + sigma_quad_per_m * z * z)
        if disparity_step_px > 0.0 and z > 0.0:
            disp = math.floor(fb_px_m / z / disparity_step_px + 0.5) * disparity_step_px
            if disp <= 0.0:
                continue
            z = fb_px_m / disp
        if z < depth_min_m or z > depth_max_m:
            continue
        out[v, u] = np.uint16(math.floor(z * 1000.0 + 0.5))


@njit(cache=True, parallel=True)
def _sensor_parallel(kinds, co, params_cam, depth, hit, normal, uniform, fx, fy, cx, cy, model):
    out = np.zeros(depth.shape, dtype=np.uint16)
    for v in prange(depth.shape[0]):
        _sensor_row(v, kinds, co, params_cam, depth, hit, normal, uniform, fx, fy, cx, cy, model, out)
    return out


@njit(cache=True)
def _sensor_serial(kinds, co, params_cam, depth, hit, normal, uniform, fx, fy, cx, cy, model):
    out = np.zeros(depth.shape, dtype=np.uint16)
    for v in range(depth.shape[0]):
        _sensor_row(v, kinds, co, params_cam, depth, hit, normal, uniform, fx, fy, cx, cy, model, out)
    return out


class DepthCamera:
    """A simulated depth sensor with pinhole intrinsics (default PrimeSense 640x480).

    Noise: sigma_base_m + sigma_quad_per_m * z^2 (z in m), then disparity steps of
    disparity_step_px for a projector-camera baseline of baseline_m (0 disables), then rounding
    to mm. Incidence beyond grazing_start_deg drops pixels with a probability rising linearly to
    1 at grazing_max_deg; dropout_prob drops any pixel at random. No return (0) below
    depth_min_m or beyond depth_max_m. parallel: numba threads (off: one thread, which wins on
    a machine other jobs keep busy). seed seeds the camera's own noise stream.
    """

    def __init__(
        self,
        intrinsics: Intrinsics = PRIMESENSE,
        depth_min_m: float = 0.3,
        depth_max_m: float = 5.0,
        sigma_base_m: float = 0.0012,
        sigma_quad_per_m: float = 0.0019,
        baseline_m: float = 0.075,
        disparity_step_px: float = 0.125,
        grazing_start_deg: float = 70.0,
        grazing_max_deg: float = 85.0,
        dropout_prob: float = 0.002,
        tile_px: int = 16,
        parallel: bool = True,
        seed: int = 0,
    ):
        if not 0.0 <= depth_min_m < depth_max_m:
            raise ValueError(f"need 0 <= depth_min_m < depth_max_m, got {depth_min_m}, {depth_max_m}")
        if depth_max_m > 65.535:
            raise ValueError(f"depth_max_m {depth_max_m} does not fit uint16 millimetres")
        if sigma_base_m < 0 or sigma_quad_per_m < 0 or disparity_step_px < 0 or baseline_m <= 0:
            raise ValueError("noise parameters must be non-negative (baseline_m positive)")
        if not 0.0 <= grazing_start_deg <= grazing_max_deg <= 90.0:
            raise ValueError(f"need 0 <= grazing_start_deg <= grazing_max_deg <= 90, got {grazing_start_deg}, {grazing_max_deg}")
        if not 0.0 <= dropout_prob < 1.0:
            raise ValueError(f"dropout_prob must be in [0, 1), got {dropout_prob}")
        if tile_px < 1:
            raise ValueError(f"tile_px must be positive, got {tile_px}")
        self.intrinsics = intrinsics
        self.depth_min_m, self.depth_max_m = float(depth_min_m), float(depth_max_m)
        self.sigma_base_m, self.sigma_quad_per_m = float(sigma_base_m), float(sigma_quad_per_m)
        self.baseline_m, self.disparity_step_px = float(baseline_m), float(disparity_step_px)
        self.grazing_start_deg, self.grazing_max_deg = float(grazing_start_deg), float(grazing_max_deg)
        self.dropout_prob = float(dropout_prob)
        self.tile_px = int(tile_px)
        self.parallel = bool(parallel)
        self.seed = int(seed)
        self._rng = np.random.default_rng(seed)

    def _model(self) -> np.ndarray:
        """The sensor model parameters as _sensor_row reads them."""
        return np.array(
            [
                self.depth_min_m,
                self.depth_max_m,
                self.sigma_base_m,
                self.sigma_quad_per_m,
                self.intrinsics.fx * self.baseline_m,
                self.disparity_step_px,
                math.cos(math.radians(self.grazing_start_deg)),
                math.cos(math.radians(self.grazing_max_deg)),
                self.dropout_prob,
            ]
        )

    def _cast(self, scene, T_world_cam):
        """(depth [H,W] float32 m, hit [H,W] int32, ray coefficients, camera-frame params)."""
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_cam must be a finite 4x4 matrix, got shape {T.shape}")
        R_wc, t_wc = T[:3, :3], T[:3, 3]
        R = np.ascontiguousarray(R_wc.T)
        t = np.ascontiguousarray(-R_wc.T @ t_wc)
        K = self.intrinsics
        pc, oc = _to_camera(scene.kinds, scene.params, scene.obbs, R, t)
        rect, near = _screen_bounds(oc, _BOX_CORNERS, _BOX_EDGES, K.fx, K.fy, K.cx, K.cy, K.width, K.height)
        start, items = _bin_tiles(rect, near, K.width, K.height, self.tile_px)
        co = _ray_coefficients(scene.kinds, pc)
        cast = _cast_parallel if self.parallel else _cast_serial
        depth, hit = cast(scene.kinds, co, near, start, items, K.fx, K.fy, K.cx, K.cy, K.width, K.height, self.tile_px)
        return depth, hit, co, pc

    def render_exact(self, scene, T_world_cam) -> np.ndarray:
        """Exact depth z [H,W] float32 in metres (0 = no surface), no sensor model or range limits."""
        return self._cast(scene, T_world_cam)[0]

    def render(self, scene, T_world_cam, rng: np.random.Generator | None = None) -> np.ndarray:
        """Sensor depth [H,W] uint16 in mm (0 = no return). rng: noise source (default: the
        camera's own stream, so a camera built with the same seed repeats the same frames)."""
        depth, hit, co, pc = self._cast(scene, T_world_cam)
        rng = rng if rng is not None else self._rng
        normal = rng.standard_normal(depth.shape, dtype=np.float32)
        uniform = rng.random(depth.shape, dtype=np.float32)
        K = self.intrinsics
        sensor = _sensor_parallel if self.parallel else _sensor_serial
        return sensor(scene.kinds, co, pc, depth, hit, normal, uniform, K.fx, K.fy, K.cx, K.cy, self._model())

    def sigma_m(self, z_m):
        """Noise standard deviation (m) at depth z_m, before quantisation."""
        return self.sigma_base_m + self.sigma_quad_per_m * np.asarray(z_m) ** 2
