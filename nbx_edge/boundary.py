"""Boundary interpolation (paper Sec. 3.3): d_q = d_V + (d_I - d_V)/2, linear blending in overlaps.

Each voxel is decoded on its query volume, i.e. its n^3 node grid extended by e = floor(margin/t)
nodes below and e + 1 above (margin = (d_q - d_V)/2, node spacing t), so that the value of a
neighbour's decoder is known at every own node within `margin` of a face. A node at distance d
(< margin) inside a face gets own weight 0.5 + d / (2 margin) and the neighbour across that face
the rest; weights multiply over axes (edges and corners blend 4 or 8 voxels). Probabilities are
blended, then stored as logits; neighbours without a decoded grid drop out (weights renormalised).
Interior nodes keep their exact decoded value.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from nbx_edge.geometry import pack_key
from nbx_edge.neural_map import LOGIT_SCALE, hash_lookup


def band_nodes(config) -> int:
    """e: number of own nodes beyond the face node inside the overlap band (-1: interpolation off)."""
    if not config.boundary_interpolation:
        return -1
    margin = 0.5 * (config.query_size_m - config.voxel_size_m)
    return int(math.floor(margin / config.query_spacing_m + 1e-9))


@njit(cache=True, nogil=True, inline="always")
def _axis_weight(k, n, e, t_over_2m):
    """(own weight, neighbour offset, neighbour local index) along one axis for own node k."""
    if k <= e:
        return min(1.0, 0.5 + k * t_over_2m), -1, k + n
    if k >= n - e:
        return min(1.0, 0.5 + (n - k) * t_over_2m), 1, k - n
    return 1.0, 0, k


@njit(cache=True, nogil=True)
def blend(voxel_ijk, table_keys, table_slots, dense, has_raw, raw_ext, n, e, t_over_2m):
    """Blended logits [B,n,n,n] int16 for voxels [B,3] (each must have a raw grid)."""
    B = voxel_ijk.shape[0]
    out = np.empty((B, n, n, n), np.int16)
    nb = np.full((3, 3, 3), -1, np.int64)
    for b in range(B):
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    s = hash_lookup(table_keys, table_slots,
                                    pack_key(voxel_ijk[b, 0] + i - 1, voxel_ijk[b, 1] + j - 1, voxel_ijk[b, 2] + k - 1))
                    d = dense[s] if s >= 0 else -1
                    nb[i, j, k] = d if d >= 0 and has_raw[d] else -1
        own = nb[1, 1, 1]
        for x in range(n):
            wx, ox, kx = _axis_weight(x, n, e, t_over_2m)
            for y in range(n):
                wy, oy, ky = _axis_weight(y, n, e, t_over_2m)
                for z in range(n):
                    wz, oz, kz = _axis_weight(z, n, e, t_over_2m)
                    if wx == 1.0 and wy == 1.0 and wz == 1.0:
                        out[b, x, y, z] = raw_ext[own, x + e, y + e, z + e]
                        continue
                    total = 0.0
                    wsum = 0.0
                    for cx in range(2):
                        if cx == 1 and wx == 1.0:
                            continue
                        for cy in range(2):
                            if cy == 1 and wy == 1.0:
                                continue
                            for cz in range(2):
                                if cz == 1 and wz == 1.0:
                                    continue
                                d = nb[1 + cx * ox, 1 + cy * oy, 1 + cz * oz]
                                if d < 0:
                                    continue
                                w = (wx if cx == 0 else 1.0 - wx) * (wy if cy == 0 else 1.0 - wy) * \
                                    (wz if cz == 0 else 1.0 - wz)
                                lx = (x if cx == 0 else kx) + e
                                ly = (y if cy == 0 else ky) + e
                                lz = (z if cz == 0 else kz) + e
                                lg = raw_ext[d, lx, ly, lz] / LOGIT_SCALE
                                total += w / (1.0 + math.exp(-lg))
                                wsum += w
                    p = min(max(total / wsum, 1e-12), 1.0 - 1e-12)
                    q = math.ceil(math.log(p / (1.0 - p)) * LOGIT_SCALE)
                    out[b, x, y, z] = np.int16(min(max(q, -32767), 32767))
    return out


@njit(cache=True, nogil=True)
def neighbours_to_reblend(voxel_ijk, table_keys, table_slots, dense, has_raw):
    """Dense indices of voxels with a raw grid in the 26-neighbourhoods of voxel_ijk [B,3] (incl. them)."""
    out = np.empty(voxel_ijk.shape[0] * 27, np.int64)
    m = 0
    for b in range(voxel_ijk.shape[0]):
        for i in range(-1, 2):
            for j in range(-1, 2):
                for k in range(-1, 2):
                    s = hash_lookup(table_keys, table_slots,
                                    pack_key(voxel_ijk[b, 0] + i, voxel_ijk[b, 1] + j, voxel_ijk[b, 2] + k))
                    if s >= 0 and dense[s] >= 0 and has_raw[dense[s]]:
                        out[m] = dense[s]
                        m += 1
    return np.unique(out[:m])
