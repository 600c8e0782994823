"""Mesh export: marching cubes (scikit-image) at tau_occ over the decoded occupancy -> PLY.

The decoded nodes form a global lattice (spacing d_V/n, network frame), meshed in chunks of
CHUNK_VOXELS^3 voxels: chunk c holds the nodes c*C*n - 1 .. (c+1)*C*n - 1 (C*n + 1 per axis), so
neighbouring chunks share one seam plane and no cell twice. Chunks with decoded voxels and their
upper neighbours (which close the surface at the map's edge) are filled with P_occ (0 for free,
unknown or undecoded space) and meshed.
Vertices are written in the map frame.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from nbx_edge.config import EdgeConfig
from nbx_edge.geometry import pack_key, unpack_keys
from nbx_edge.neural_map import LOGIT_SCALE, VOXEL_DECODED, hash_lookup

CHUNK_VOXELS = 8


@njit(cache=True, nogil=True)
def _fill_chunk(table_keys, table_slots, qstate, dense, logits, g_lo, shape, n):
    """P_occ [shape] float32 of the nodes g_lo + (i, j, k); 0 outside decoded voxels."""
    vol = np.zeros((shape[0], shape[1], shape[2]), np.float32)
    v_lo = np.empty(3, np.int64)
    v_hi = np.empty(3, np.int64)
    for a in range(3):
        v_lo[a] = g_lo[a] // n
        v_hi[a] = (g_lo[a] + shape[a] - 1) // n
    for v0 in range(v_lo[0], v_hi[0] + 1):
        for v1 in range(v_lo[1], v_hi[1] + 1):
            for v2 in range(v_lo[2], v_hi[2] + 1):
                s = hash_lookup(table_keys, table_slots, pack_key(v0, v1, v2))
                if s < 0 or qstate[s] != VOXEL_DECODED:
                    continue
                d = dense[s]
                for x in range(n):
                    i = v0 * n + x - g_lo[0]
                    if i < 0 or i >= shape[0]:
                        continue
                    for y in range(n):
                        j = v1 * n + y - g_lo[1]
                        if j < 0 or j >= shape[1]:
                            continue
                        for z in range(n):
                            kk = v2 * n + z - g_lo[2]
                            if kk < 0 or kk >= shape[2]:
                                continue
                            lg = np.float32(logits[d, x, y, z]) / np.float32(LOGIT_SCALE)
                            vol[i, j, kk] = np.float32(1.0) / (np.float32(1.0) + np.exp(-lg))
    return vol


def mesh_arrays(arrays: dict, config: EdgeConfig, tau_occ: float):
    """(vertices [V,3] float64 map frame, faces [F,3] int64) of the P_occ = tau_occ surface."""
    from skimage.measure import marching_cubes

    from nbx_edge.neural_map import _rehash, _pow2

    n = config.queries_per_axis
    t = config.query_spacing_m
    origin = np.asarray(config.lattice_origin_net_m, np.float64)
    decoded = arrays["qstate"] == VOXEL_DECODED
    if not np.any(decoded):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    keys = arrays["slot_keys"]
    table_keys, table_slots = _rehash(keys, keys.shape[0], _pow2(2 * keys.shape[0] + 2))
    ijk = unpack_keys(keys[decoded])
    base = np.unique(np.floor_divide(ijk, CHUNK_VOXELS), axis=0)
    offsets = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    chunks = np.unique((base[:, None, :] + offsets[None]).reshape(-1, 3), axis=0)
    verts, faces, nv = [], [], 0
    T_map_net = config.map_from_network
    for c in chunks:
        g_lo = c * CHUNK_VOXELS * n - 1
        shape = np.full(3, CHUNK_VOXELS * n + 1, np.int64)
        vol = _fill_chunk(table_keys, table_slots, arrays["qstate"], arrays["dense"], arrays["logits"],
                          g_lo.astype(np.int64), shape, n)
        if vol.max() < tau_occ:
            continue
        v, f, _, _ = marching_cubes(vol, level=tau_occ, allow_degenerate=False)
        p_net = origin + (g_lo + v.astype(np.float64)) * t
        verts.append(p_net @ T_map_net[:3, :3].T + T_map_net[:3, 3])
        faces.append(f.astype(np.int64) + nv)
        nv += v.shape[0]
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(verts), np.concatenate(faces)


def export_mesh(path, arrays: dict, config: EdgeConfig, logit_tau: float) -> dict:
    """Write the mesh of a map snapshot (Edge._snapshot) to a binary PLY; returns its sizes."""
    from nbx_edge.sim.ply import write_ply

    tau = float(1.0 / (1.0 + np.exp(-logit_tau)))
    v, f = mesh_arrays(arrays, config, tau)
    write_ply(path, v, f, double=False)
    return {"vertices": int(v.shape[0]), "faces": int(f.shape[0])}
