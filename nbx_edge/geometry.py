"""Frame geometry in numba: depth -> points, seeded sampling, transforms, voxel binning, ray carving.

Lattice (network frame, y-up): voxel (i, j, k) covers [o + (i,j,k) d_V, o + (i,j,k) d_V + d_V); its
input volume is that cube grown by (d_I - d_V)/2 on every side, so a point feeds up to 8 voxels.
Bounds are computed in float32 exactly as the reference does (q_lo = o + k d_V, q_hi = q_lo + d_V,
centre = (q_lo + q_hi)/2, input = centre -/+ d_I/2) and a point belongs to an input volume when
lo <= p <= hi on all axes (both inclusive, float32). Voxel indices are packed into one int64 key
(21 bits per axis, offset 2^20), whose ascending order is x slowest, z fastest.
"""

from __future__ import annotations

import numpy as np
from numba import njit

KEY_OFFSET = 1 << 20
KEY_MASK = (1 << 21) - 1
MAX_INDEX = KEY_OFFSET - 1  # voxel indices must lie in [-2^20, 2^20 - 1]


@njit(cache=True, nogil=True, inline="always")
def pack_key(i, j, k):
    return ((np.int64(i) + KEY_OFFSET) << 42) | ((np.int64(j) + KEY_OFFSET) << 21) | (np.int64(k) + KEY_OFFSET)


@njit(cache=True, nogil=True)
def unpack_keys(keys):
    """int64 keys [B] -> voxel indices [B,3] int64."""
    out = np.empty((keys.shape[0], 3), np.int64)
    for b in range(keys.shape[0]):
        key = keys[b]
        out[b, 0] = ((key >> 42) & KEY_MASK) - KEY_OFFSET
        out[b, 1] = ((key >> 21) & KEY_MASK) - KEY_OFFSET
        out[b, 2] = (key & KEY_MASK) - KEY_OFFSET
    return out


@njit(cache=True, nogil=True)
def pack_keys(ijk):
    """Voxel indices [B,3] -> int64 keys [B]."""
    out = np.empty(ijk.shape[0], np.int64)
    for b in range(ijk.shape[0]):
        out[b] = pack_key(ijk[b, 0], ijk[b, 1], ijk[b, 2])
    return out


@njit(cache=True, nogil=True)
def voxel_bounds(ijk, origin, voxel_size, input_size):
    """Float32 bounds of voxels [B,3]: (query_lo, query_hi, input_lo, input_hi), each [B,3]."""
    B = ijk.shape[0]
    qlo = np.empty((B, 3), np.float32)
    qhi = np.empty((B, 3), np.float32)
    ilo = np.empty((B, 3), np.float32)
    ihi = np.empty((B, 3), np.float32)
    vs = np.float32(voxel_size)
    half = np.float32(input_size / 2.0)
    two = np.float32(2.0)
    for b in range(B):
        for a in range(3):
            lo = np.float32(origin[a]) + np.float32(ijk[b, a]) * vs
            hi = lo + vs
            c = (lo + hi) / two
            qlo[b, a] = lo
            qhi[b, a] = hi
            ilo[b, a] = c - half
            ihi[b, a] = c + half
    return qlo, qhi, ilo, ihi


def crop_bounds(ijk: np.ndarray, origin, voxel_size_m: float, input_size_m: float):
    """Python wrapper of voxel_bounds for any int array [B,3]."""
    return voxel_bounds(np.ascontiguousarray(ijk, dtype=np.int64), np.asarray(origin, np.float64),
                        float(voxel_size_m), float(input_size_m))


# ------------------------------------------------------------------------------------------------
# Depth -> points


@njit(cache=True, nogil=True)
def valid_pixels(depth, units_per_m, depth_min, depth_max):
    """Flat indices (row-major, int64) of pixels with depth_min < z < depth_max.

    depth: [H,W] uint16 (z = float32(d) / units_per_m, in float32 as the reference) or float32
    metres (NaN and 0 invalid). Returns [n_valid].
    """
    H, W = depth.shape
    out = np.empty(H * W, np.int64)
    n = 0
    scale = np.float32(units_per_m)
    zmin = np.float32(depth_min)
    zmax = np.float32(depth_max)
    for v in range(H):
        for u in range(W):
            z = np.float32(depth[v, u]) / scale
            if z > zmin and z < zmax and z != 0:
                out[n] = v * W + u
                n += 1
    return out[:n]


@njit(cache=True, nogil=True)
def _splitmix64(state):
    state = (state + np.uint64(0x9E3779B97F4A7C15)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    z = state
    z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    return state, z ^ (z >> np.uint64(31))


@njit(cache=True, nogil=True)
def sample_without_replacement(n, k, seed):
    """k distinct indices of range(n), uniformly at random (partial Fisher-Yates, splitmix64 seed).

    Returns int64 [k] in draw order. Deterministic for a given (n, k, seed).
    """
    perm = np.arange(n)
    state = np.uint64(seed)
    for i in range(k):
        state, r = _splitmix64(state)
        j = i + np.int64(r % np.uint64(n - i))
        t = perm[i]
        perm[i] = perm[j]
        perm[j] = t
    return perm[:k].copy()


@njit(cache=True, nogil=True)
def depth_points(depth, pixels, units_per_m, fx, fy, cx, cy, T):
    """Points [k,3] float64 of flat pixel indices [k] of a depth frame (pinhole: camera optical
    x right, y down, z forward = depth / units_per_m), moved by T (4x4, camera optical -> target
    frame; the identity gives camera points)."""
    out = np.empty((pixels.shape[0], 3), np.float64)
    depth_points_into(depth, pixels, units_per_m, fx, fy, cx, cy, T, out, 0, pixels.shape[0])
    return out


@njit(cache=True, nogil=True)
def depth_points_into(depth, pixels, units_per_m, fx, fy, cx, cy, T, out, i0, i1):
    """`depth_points` of pixels[i0:i1] into out[i0:i1] (row blocks for several threads)."""
    W = depth.shape[1]
    scale = np.float32(units_per_m)
    for i in range(i0, i1):
        v = pixels[i] // W
        u = pixels[i] - v * W
        z = np.float64(np.float32(depth[v, u]) / scale)
        x = (u - cx) * z / fx
        y = (v - cy) * z / fy
        for a in range(3):
            out[i, a] = T[a, 0] * x + T[a, 1] * y + T[a, 2] * z + T[a, 3]


@njit(cache=True, nogil=True)
def transform_points_f32(T, points):
    """Apply a 4x4 float64 transform to points [N,3] (any float dtype); float32 [N,3] out."""
    N = points.shape[0]
    out = np.empty((N, 3), np.float32)
    for i in range(N):
        x = np.float64(points[i, 0])
        y = np.float64(points[i, 1])
        z = np.float64(points[i, 2])
        for a in range(3):
            out[i, a] = np.float32(T[a, 0] * x + T[a, 1] * y + T[a, 2] * z + T[a, 3])
    return out


def sample_count(n_valid: int, ratio: float) -> int:
    """Number of points kept from n_valid (int(n * ratio), as the reference)."""
    return int(n_valid * ratio)


# ------------------------------------------------------------------------------------------------
# Binning


@njit(cache=True, nogil=True)
def bin_points(points, origin, voxel_size, input_size, threshold_fraction):
    """Bin points [N,3] float32 (network frame) into every overlapping input volume.

    Candidate voxels come from the points themselves (no bounds). A voxel is selected when its
    input volume holds more than threshold_fraction * N points.
    Returns (keys [B] int64 ascending, point_index [M] int64, crop_index [M] int64 in 0..B-1 with
    the points of a crop in their original order and crops in key order, counts [B] int64,
    all_keys [C], all_counts [C]: every candidate voxel with >= 1 point and its count).
    """
    N = points.shape[0]
    vs = np.float32(voxel_size)
    half = np.float32(input_size / 2.0)
    two = np.float32(2.0)
    o = np.empty(3, np.float32)
    for a in range(3):
        o[a] = np.float32(origin[a])
    # candidate index range per point and axis: the voxel of the point and its two neighbours,
    # tested with the exact float32 bounds.
    cand = np.empty((N, 3, 3), np.int64)  # [point, axis, slot]
    ncand = np.zeros((N, 3), np.int64)
    total = 0
    for i in range(N):
        prod = 1
        for a in range(3):
            p = points[i, a]
            kc = np.int64(np.floor((np.float64(p) - np.float64(o[a])) / np.float64(vs)))
            m = 0
            for k in range(kc - 1, kc + 2):
                lo = o[a] + np.float32(k) * vs
                c = (lo + (lo + vs)) / two
                if c - half <= p and p <= c + half:
                    cand[i, a, m] = k
                    m += 1
            ncand[i, a] = m
            prod *= m
        total += prod
    keys = np.empty(total, np.int64)
    pidx = np.empty(total, np.int64)
    t = 0
    for i in range(N):
        for x in range(ncand[i, 0]):
            for y in range(ncand[i, 1]):
                for z in range(ncand[i, 2]):
                    keys[t] = pack_key(cand[i, 0, x], cand[i, 1, y], cand[i, 2, z])
                    pidx[t] = i
                    t += 1
    order = np.argsort(keys, kind="mergesort")  # stable: points keep their order within a voxel
    skeys = keys[order]
    spidx = pidx[order]
    # group
    n_groups = 0
    for t in range(total):
        if t == 0 or skeys[t] != skeys[t - 1]:
            n_groups += 1
    all_keys = np.empty(n_groups, np.int64)
    all_counts = np.zeros(n_groups, np.int64)
    start = np.empty(n_groups + 1, np.int64)
    g = -1
    for t in range(total):
        if t == 0 or skeys[t] != skeys[t - 1]:
            g += 1
            all_keys[g] = skeys[t]
            start[g] = t
        all_counts[g] += 1
    start[n_groups] = total
    thr = threshold_fraction * N
    keep = np.zeros(n_groups, np.bool_)
    n_keep = 0
    m_keep = 0
    for g in range(n_groups):
        if all_counts[g] > thr:
            keep[g] = True
            n_keep += 1
            m_keep += all_counts[g]
    sel_keys = np.empty(n_keep, np.int64)
    counts = np.empty(n_keep, np.int64)
    point_index = np.empty(m_keep, np.int64)
    crop_index = np.empty(m_keep, np.int64)
    b = 0
    t2 = 0
    for g in range(n_groups):
        if keep[g]:
            sel_keys[b] = all_keys[g]
            counts[b] = all_counts[g]
            for t in range(start[g], start[g + 1]):
                point_index[t2] = spidx[t]
                crop_index[t2] = b
                t2 += 1
            b += 1
    return sel_keys, point_index, crop_index, counts, all_keys, all_counts


@njit(cache=True, nogil=True)
def points_in_volumes(points, lo, hi):
    """(point_index [M], volume_index [M]) of the points [N,3] float32 inside input volumes [lo, hi]
    ([K,3] float32, voxel_bounds), bounds inclusive on every axis (bin_points' test), by volume."""
    n_in = 0
    for k in range(lo.shape[0]):
        for i in range(points.shape[0]):
            if (lo[k, 0] <= points[i, 0] <= hi[k, 0] and lo[k, 1] <= points[i, 1] <= hi[k, 1]
                    and lo[k, 2] <= points[i, 2] <= hi[k, 2]):
                n_in += 1
    pidx = np.empty(n_in, np.int64)
    vidx = np.empty(n_in, np.int64)
    m = 0
    for k in range(lo.shape[0]):
        for i in range(points.shape[0]):
            if (lo[k, 0] <= points[i, 0] <= hi[k, 0] and lo[k, 1] <= points[i, 1] <= hi[k, 1]
                    and lo[k, 2] <= points[i, 2] <= hi[k, 2]):
                pidx[m] = i
                vidx[m] = k
                m += 1
    return pidx, vidx


@njit(cache=True, nogil=True)
def voxel_keys_of_points(points, origin, voxel_size):
    """Unique keys [U] (ascending) of the voxel cubes [lo, lo + d_V) containing points [N,3].

    Consecutive points mostly share a cube, so only key changes are kept before the sort. The
    product with 1/d_V (4x faster here than the division) may put a point within an ulp of a face
    in the neighbouring cube."""
    inv = 1.0 / voxel_size
    out = np.empty(points.shape[0], np.int64)
    m = 0
    last = np.int64(-2)
    for i in range(points.shape[0]):
        key = pack_key(np.int64(np.floor((np.float64(points[i, 0]) - origin[0]) * inv)),
                       np.int64(np.floor((np.float64(points[i, 1]) - origin[1]) * inv)),
                       np.int64(np.floor((np.float64(points[i, 2]) - origin[2]) * inv)))
        if key != last:
            out[m] = key
            m += 1
            last = key
    return np.unique(out[:m])


@njit(cache=True, nogil=True)
def _set_insert(table, key):
    mask = table.shape[0] - 1
    h = (key * np.int64(-7046029254386353131)) >> np.int64(17)
    idx = h & mask
    while True:
        cur = table[idx]
        if cur == key:
            return False
        if cur == np.int64(-1):
            table[idx] = key
            return True
        idx = (idx + 1) & mask


@njit(cache=True, nogil=True)
def carve_rays(points, sensor_origin, origin, voxel_size, max_voxels_per_ray):
    """Unique keys [U] of the voxels crossed by the segments sensor_origin -> points[i].

    3-D DDA (Amanatides-Woo) over the voxel lattice, network frame; includes the end voxel.
    A ray crossing more than max_voxels_per_ray voxels is cut there.
    """
    N = points.shape[0]
    cap = 1024
    while cap < 8 * N + 64:
        cap *= 2
    table = np.full(cap * 4, np.int64(-1))
    out = np.empty(cap, np.int64)
    n_out = 0
    s = np.empty(3, np.float64)
    for a in range(3):
        s[a] = (sensor_origin[a] - origin[a]) / voxel_size
    cur = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    tmax = np.empty(3, np.float64)
    tdelta = np.empty(3, np.float64)
    end = np.empty(3, np.int64)
    for i in range(N):
        for a in range(3):
            e = (np.float64(points[i, a]) - origin[a]) / voxel_size
            d = e - s[a]
            cur[a] = np.int64(np.floor(s[a]))
            end[a] = np.int64(np.floor(e))
            if d > 0:
                step[a] = 1
                tdelta[a] = 1.0 / d
                tmax[a] = (cur[a] + 1 - s[a]) / d
            elif d < 0:
                step[a] = -1
                tdelta[a] = -1.0 / d
                tmax[a] = (s[a] - cur[a]) / (-d)
            else:
                step[a] = 0
                tdelta[a] = np.inf
                tmax[a] = np.inf
        for _ in range(max_voxels_per_ray):
            key = pack_key(cur[0], cur[1], cur[2])
            if _set_insert(table, key):
                if n_out == out.shape[0]:
                    bigger = np.empty(out.shape[0] * 2, np.int64)
                    bigger[:n_out] = out[:n_out]
                    out = bigger
                    # keep the set sparse
                    if 2 * n_out > table.shape[0] // 2:
                        new_table = np.full(table.shape[0] * 4, np.int64(-1))
                        for q in range(n_out):
                            _set_insert(new_table, out[q])
                        _set_insert(new_table, key)  # the new table must hold it too
                        table = new_table
                out[n_out] = key
                n_out += 1
            if cur[0] == end[0] and cur[1] == end[1] and cur[2] == end[2]:
                break
            a = 0
            if tmax[1] < tmax[a]:
                a = 1
            if tmax[2] < tmax[a]:
                a = 2
            if tmax[a] > 1.0:
                break
            cur[a] += step[a]
            tmax[a] += tdelta[a]
    return np.sort(out[:n_out])


@njit(cache=True, nogil=True)
def transform_points_f64(T, points):
    """Apply a 4x4 float64 transform to points [N,3] float64; float64 [N,3] out."""
    N = points.shape[0]
    out = np.empty((N, 3), np.float64)
    for i in range(N):
        for a in range(3):
            out[i, a] = T[a, 0] * points[i, 0] + T[a, 1] * points[i, 1] + T[a, 2] * points[i, 2] + T[a, 3]
    return out
