"""Occupancy queries in numba over a NeuralMap's arrays (network frame, metres).

The decoded occupancy lives on a global node lattice: node g (int [3]) sits at o + g t with
t = d_V / n; it belongs to voxel floor(g / n), local index g mod n (the reference's query grid
q_lo + k t, k = 0..n-1). A point takes the state of its nearest node.

- ``occupancy``: per point, (P_occ, state): the state of its nearest node by the rules of
  neural_map's module docstring (node evidence first, then the decoded net); P_occ is the net's
  (sigmoid of the node logit), NaN where the voxel is not decoded, 0.0 in a FREE voxel.
- ``is_free``: true iff every node within radius + t*sqrt(3)/2 of the segment is FREE (UNKNOWN
  nodes count as free only with unknown_is_free). Every point within `radius` of the segment has
  its nearest node in that set, so a true answer covers the whole swept capsule.
- ``ray_ranges``: distance along each ray to the first non-free sample.
The batch kernels loop the scalar kernel, so scalar and batch answers are identical;
``is_free_map_segment`` is the scalar call from Python (map-frame segment, transformed in the kernel).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from nbx_edge.geometry import pack_key
from nbx_edge.neural_map import BLOCK, EV_UNSEEN, LOGIT_SCALE, VOXEL_DECODED, VOXEL_FREE, hash_lookup

UNKNOWN = np.uint8(0)
FREE = np.uint8(1)
OCCUPIED = np.uint8(2)
STATE_NAMES = {0: "unknown", 1: "free", 2: "occupied"}


@njit(cache=True, nogil=True, inline="always")
def _local_state(maps, s, x, y, z, thr_q):
    """(state, logit) of local node (x, y, z) of slot s >= 0; logit: the net's (NaN where the voxel is
    not decoded, -inf in a free voxel). The rules are neural_map's module docstring."""
    table_keys, table_slots, qstate, dense, ev, logits, evidence, block_max, voxel_max, ev_clear = maps
    q = qstate[s]
    e = ev[s]
    if q == VOXEL_FREE and e < 0:
        return FREE, -np.inf
    decoded = q == VOXEL_DECODED
    lq = logits[dense[s], x, y, z] if decoded else np.int16(0)
    lg = np.float64(lq) / LOGIT_SCALE if decoded else np.nan
    if e >= 0:
        L = evidence[e, x, y, z]
        if L == EV_UNSEEN:
            return UNKNOWN, lg
        if L > 0:
            return OCCUPIED, lg
        if not decoded or L <= ev_clear[0]:
            return FREE, lg
    elif not decoded:
        return UNKNOWN, lg
    if lq < thr_q:
        return FREE, lg
    return OCCUPIED, lg


@njit(cache=True, nogil=True, inline="always")
def _slot_state(maps, s, g0, g1, g2, v0, v1, v2, n, thr_q):
    if s < 0:
        return UNKNOWN, np.nan
    return _local_state(maps, s, g0 - v0 * n, g1 - v1 * n, g2 - v2 * n, thr_q)


@njit(cache=True, nogil=True)
def node_state(maps, g0, g1, g2, n, thr_q):
    """(state, logit) of global node (g0, g1, g2); logit: the net's, NaN where not decoded, -inf in a free voxel.

    thr_q: the quantized threshold (neural_map.quantized_threshold of logit(tau_occ)).
    """
    v0, v1, v2 = g0 // n, g1 // n, g2 // n
    s = hash_lookup(maps[0], maps[1], pack_key(v0, v1, v2))
    return _slot_state(maps, s, g0, g1, g2, v0, v1, v2, n, thr_q)


@njit(cache=True, nogil=True)
def occupancy_batch(maps, points, origin, spacing, n, thr_q):
    """points [N,3] (network frame) -> (the net's P_occ [N] float32: NaN where not decoded, 0 in free
    voxels; state [N] uint8)."""
    N = points.shape[0]
    prob = np.empty(N, np.float32)
    state = np.empty(N, np.uint8)
    last_key = np.int64(-1)
    s = -1
    for i in range(N):
        g0 = np.int64(np.floor((points[i, 0] - origin[0]) / spacing + 0.5))
        g1 = np.int64(np.floor((points[i, 1] - origin[1]) / spacing + 0.5))
        g2 = np.int64(np.floor((points[i, 2] - origin[2]) / spacing + 0.5))
        v0, v1, v2 = g0 // n, g1 // n, g2 // n
        key = pack_key(v0, v1, v2)
        if key != last_key:  # consecutive points mostly share a voxel
            s = hash_lookup(maps[0], maps[1], key)
            last_key = key
        st, lg = _slot_state(maps, s, g0, g1, g2, v0, v1, v2, n, thr_q)
        state[i] = st
        if np.isnan(lg):
            prob[i] = np.nan
        elif lg == -np.inf:
            prob[i] = 0.0
        else:
            prob[i] = 1.0 / (1.0 + math.exp(-lg))
    return prob, state


@njit(cache=True, nogil=True, inline="always")
def _point_seg_dist2(px, py, pz, ax, ay, az, dx, dy, dz, dd):
    wx, wy, wz = px - ax, py - ay, pz - az
    t = 0.0
    if dd > 0.0:
        t = (wx * dx + wy * dy + wz * dz) / dd
        t = min(max(t, 0.0), 1.0)
    ex, ey, ez = wx - t * dx, wy - t * dy, wz - t * dz
    return ex * ex + ey * ey + ez * ez


@njit(cache=True, nogil=True)
def _box_seg_dist2(lo, hi, ax, ay, az, dx, dy, dz):
    """Squared distance between box [lo, hi] and segment a + t d, t in [0,1] (golden section)."""
    a, b = 0.0, 1.0
    gr = 0.6180339887498949

    def f(t):
        r = 0.0
        for k in range(3):
            p = (ax, ay, az)[k] + t * (dx, dy, dz)[k]
            if p < lo[k]:
                r += (lo[k] - p) ** 2
            elif p > hi[k]:
                r += (p - hi[k]) ** 2
        return r

    c = b - gr * (b - a)
    d = a + gr * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(40):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - gr * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + gr * (b - a)
            fd = f(d)
    return min(fc, fd, f(0.0), f(1.0))


PIECE_M = 2.0  # long segments are checked as pieces of at most this length (same answer, less work)


@njit(cache=True, nogil=True)
def is_free_one(maps, a, b, radius, unknown_is_free, origin, spacing, n, thr_q):
    """Scalar kernel: segment a -> b [3] (network frame). See the module docstring.

    The capsule of a segment is the union of its pieces' capsules, so a long segment is checked
    piece by piece (the work then grows with its length, not with its bounding box).
    """
    length = math.sqrt((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2 + (b[2] - a[2]) ** 2)
    pieces = max(1, int(math.ceil(length / PIECE_M)))
    p0 = np.empty(3)
    p1 = np.empty(3)
    for i in range(pieces):
        for k in range(3):
            p0[k] = a[k] + (b[k] - a[k]) * (i / pieces)
            p1[k] = a[k] + (b[k] - a[k]) * ((i + 1) / pieces)
        if not _is_free_piece(maps, p0, p1, radius, unknown_is_free, origin, spacing, n, thr_q):
            return False
    return True


@njit(cache=True, nogil=True)
def is_free_map_segment(maps, T_net_map, segment_map, radius, unknown_is_free, origin, spacing, n, thr_q):
    """Scalar entry from Python: segment [2,3] in the MAP frame, moved by T_net_map [4,4] here (one
    call, no temporaries). Returns 1 (free), 0 (not free) or -1 (a coordinate is not finite)."""
    for k in range(3):
        if not (math.isfinite(segment_map[0, k]) and math.isfinite(segment_map[1, k])):
            return -1
    a = np.empty(3)
    b = np.empty(3)
    for k in range(3):
        a[k] = (T_net_map[k, 0] * segment_map[0, 0] + T_net_map[k, 1] * segment_map[0, 1]
                + T_net_map[k, 2] * segment_map[0, 2] + T_net_map[k, 3])
        b[k] = (T_net_map[k, 0] * segment_map[1, 0] + T_net_map[k, 1] * segment_map[1, 1]
                + T_net_map[k, 2] * segment_map[1, 2] + T_net_map[k, 3])
    return 1 if is_free_one(maps, a, b, radius, unknown_is_free, origin, spacing, n, thr_q) else 0


@njit(cache=True, nogil=True)
def _is_free_piece(maps, a, b, radius, unknown_is_free, origin, spacing, n, thr_q):
    R = radius + spacing * 0.8660254037844386
    R2 = R * R
    ax, ay, az = a[0], a[1], a[2]
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    dd = dx * dx + dy * dy + dz * dz
    # node index range of the capsule's bounding box
    gmin = np.empty(3, np.int64)
    gmax = np.empty(3, np.int64)
    for k in range(3):
        lo = min(a[k], b[k]) - R
        hi = max(a[k], b[k]) + R
        gmin[k] = np.int64(np.ceil((lo - origin[k]) / spacing))
        gmax[k] = np.int64(np.floor((hi - origin[k]) / spacing))
    table_keys, table_slots, qstate, dense, ev, logits, evidence, block_max, voxel_max, ev_clear = maps
    blo = np.empty(3, np.float64)
    bhi = np.empty(3, np.float64)
    vox_lo = np.empty(3, np.int64)
    kmin = np.empty(3, np.int64)
    kmax = np.empty(3, np.int64)
    for v0 in range(gmin[0] // n, gmax[0] // n + 1):
        for v1 in range(gmin[1] // n, gmax[1] // n + 1):
            for v2 in range(gmin[2] // n, gmax[2] // n + 1):
                vox_lo[0], vox_lo[1], vox_lo[2] = v0 * n, v1 * n, v2 * n
                for k in range(3):
                    kmin[k] = max(gmin[k] - vox_lo[k], 0)
                    kmax[k] = min(gmax[k] - vox_lo[k], n - 1)
                    blo[k] = origin[k] + (vox_lo[k] + kmin[k]) * spacing
                    bhi[k] = origin[k] + (vox_lo[k] + kmax[k]) * spacing
                if _box_seg_dist2(blo, bhi, ax, ay, az, dx, dy, dz) > R2:
                    continue
                s = hash_lookup(table_keys, table_slots, pack_key(v0, v1, v2))
                q = qstate[s] if s >= 0 else np.uint8(0)
                if q == VOXEL_FREE and ev[s] < 0:
                    continue
                if s < 0 or (q != VOXEL_DECODED and ev[s] < 0):  # unknown voxel
                    if unknown_is_free:
                        continue
                    # not free if any of its nodes is within R
                    for x in range(kmin[0], kmax[0] + 1):
                        px = origin[0] + (vox_lo[0] + x) * spacing
                        for y in range(kmin[1], kmax[1] + 1):
                            py = origin[1] + (vox_lo[1] + y) * spacing
                            for z in range(kmin[2], kmax[2] + 1):
                                pz = origin[2] + (vox_lo[2] + z) * spacing
                                if _point_seg_dist2(px, py, pz, ax, ay, az, dx, dy, dz, dd) <= R2:
                                    return False
                    continue
                if voxel_max[s] < thr_q:
                    continue
                for bx in range(kmin[0] // BLOCK, kmax[0] // BLOCK + 1):
                    for by in range(kmin[1] // BLOCK, kmax[1] // BLOCK + 1):
                        for bz in range(kmin[2] // BLOCK, kmax[2] // BLOCK + 1):
                            if block_max[s, bx, by, bz] < thr_q:
                                continue
                            x0 = max(bx * BLOCK, kmin[0])
                            x1 = min(bx * BLOCK + BLOCK - 1, kmax[0])
                            y0 = max(by * BLOCK, kmin[1])
                            y1 = min(by * BLOCK + BLOCK - 1, kmax[1])
                            z0 = max(bz * BLOCK, kmin[2])
                            z1 = min(bz * BLOCK + BLOCK - 1, kmax[2])
                            # cheap cull: block centre distance vs R + half-diagonal
                            cx = origin[0] + (vox_lo[0] + 0.5 * (x0 + x1)) * spacing
                            cy = origin[1] + (vox_lo[1] + 0.5 * (y0 + y1)) * spacing
                            cz = origin[2] + (vox_lo[2] + 0.5 * (z0 + z1)) * spacing
                            hd = 0.5 * spacing * math.sqrt((x1 - x0) ** 2 + (y1 - y0) ** 2 + (z1 - z0) ** 2)
                            if _point_seg_dist2(cx, cy, cz, ax, ay, az, dx, dy, dz, dd) > (R + hd) ** 2:
                                continue
                            for x in range(x0, x1 + 1):
                                px = origin[0] + (vox_lo[0] + x) * spacing
                                for y in range(y0, y1 + 1):
                                    py = origin[1] + (vox_lo[1] + y) * spacing
                                    for z in range(z0, z1 + 1):
                                        st, _ = _local_state(maps, s, x, y, z, thr_q)
                                        if st == FREE or (st == UNKNOWN and unknown_is_free):
                                            continue
                                        pz = origin[2] + (vox_lo[2] + z) * spacing
                                        if _point_seg_dist2(px, py, pz, ax, ay, az, dx, dy, dz, dd) <= R2:
                                            return False
    return True


@njit(cache=True, nogil=True)
def is_free_batch(maps, segments, radius, unknown_is_free, origin, spacing, n, thr_q):
    """segments [N,2,3] (network frame) -> bool [N]; each entry equals is_free_one."""
    out = np.empty(segments.shape[0], np.bool_)
    for i in range(segments.shape[0]):
        out[i] = is_free_one(maps, segments[i, 0], segments[i, 1], radius, unknown_is_free,
                             origin, spacing, n, thr_q)
    return out


@njit(cache=True, nogil=True)
def ray_ranges(maps, ray_origin, directions, max_range, step, origin, spacing, n, thr_q):
    """March rays from ray_origin [3] along unit directions [K,3] (network frame).

    Returns (range [K] float32, state [K] uint8): the distance of the first sample that is
    OCCUPIED or UNKNOWN and that state, or (max_range, FREE) when all samples up to max_range
    are free. Samples are at 0, step, 2 step, ..., max_range.
    """
    K = directions.shape[0]
    rng = np.empty(K, np.float32)
    st = np.empty(K, np.uint8)
    n_steps = int(math.floor(max_range / step + 1e-9))
    for r in range(K):
        rng[r] = max_range
        st[r] = FREE
        last_key = np.int64(-1)
        slot = -1
        for i in range(n_steps + 1):
            dist = min(i * step, max_range)
            g0 = np.int64(np.floor((ray_origin[0] + dist * directions[r, 0] - origin[0]) / spacing + 0.5))
            g1 = np.int64(np.floor((ray_origin[1] + dist * directions[r, 1] - origin[1]) / spacing + 0.5))
            g2 = np.int64(np.floor((ray_origin[2] + dist * directions[r, 2] - origin[2]) / spacing + 0.5))
            v0, v1, v2 = g0 // n, g1 // n, g2 // n
            key = pack_key(v0, v1, v2)
            if key != last_key:
                slot = hash_lookup(maps[0], maps[1], key)
                last_key = key
            s, lg = _slot_state(maps, slot, g0, g1, g2, v0, v1, v2, n, thr_q)
            if s != FREE:
                rng[r] = dist
                st[r] = s
                break
    return rng, st
