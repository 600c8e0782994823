"""Triangle meshes of single primitives (world frame): every vertex lies exactly on the surface.

Faces are counter-clockwise seen from outside (normals point out of the solid).
"""

from __future__ import annotations

import math

import numpy as np

from nbx_edge.sim.primitives import BOX, CAPSULE, CYLINDER, SPHERE, _segment_frame


def _grid_face(origin, u, v, nu: int, nv: int):
    """A planar patch origin + s u + t v, s,t in [0,1], split into nu x nv cells (2 triangles
    each, ordered so the normal is u x v)."""
    s = np.linspace(0.0, 1.0, nu + 1)
    t = np.linspace(0.0, 1.0, nv + 1)
    S, T = np.meshgrid(s, t, indexing="ij")
    verts = origin + S.reshape(-1, 1) * u + T.reshape(-1, 1) * v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return verts, faces


def _box_mesh(p, max_edge_m: float):
    c, h, R = p[0:3], p[3:6], p[6:15].reshape(3, 3)
    parts = []
    for ax in range(3):
        u_ax, v_ax = (ax + 1) % 3, (ax + 2) % 3
        for sgn in (-1.0, 1.0):
            n = R[:, ax] * sgn
            u, v = R[:, u_ax] * 2 * h[u_ax], R[:, v_ax] * 2 * h[v_ax]
            if sgn < 0:
                u, v = v, u
            origin = c + n * h[ax] - 0.5 * u - 0.5 * v
            nu = max(1, math.ceil(np.linalg.norm(u) / max_edge_m))
            nv = max(1, math.ceil(np.linalg.norm(v) / max_edge_m))
            parts.append(_grid_face(origin, u, v, nu, nv))
    return parts


def _n_around(radius: float, max_chord_m: float) -> int:
    return int(min(256, max(12, math.ceil(2 * math.pi * radius / max_chord_m))))


def _tube(a, R, radius, length, n_around, n_along):
    """Open tube along R's z axis from a, vertices on the circle of the radius."""
    ang = np.linspace(0.0, 2 * math.pi, n_around, endpoint=False)
    ring = radius * (np.cos(ang)[:, None] * R[:, 0] + np.sin(ang)[:, None] * R[:, 1])
    zs = np.linspace(0.0, length, n_along + 1)
    verts = (a + zs[:, None, None] * R[:, 2] + ring[None]).reshape(-1, 3)
    i = np.arange(n_along)[:, None]
    j = np.arange(n_around)[None, :]
    j1 = (j + 1) % n_around
    v00, v01 = i * n_around + j, i * n_around + j1
    v10, v11 = (i + 1) * n_around + j, (i + 1) * n_around + j1
    faces = np.concatenate([np.stack([v00, v01, v11], -1).reshape(-1, 3), np.stack([v00, v11, v10], -1).reshape(-1, 3)])
    return verts, faces


def _disc(center, R, radius, n_around, up: bool):
    """Flat cap fan (normal +R_z when up, else -R_z)."""
    ang = np.linspace(0.0, 2 * math.pi, n_around, endpoint=False)
    ring = center + radius * (np.cos(ang)[:, None] * R[:, 0] + np.sin(ang)[:, None] * R[:, 1])
    verts = np.concatenate([center[None], ring])
    j = np.arange(n_around)
    j1 = (j + 1) % n_around
    faces = np.stack([np.zeros(n_around, int), j + 1, j1 + 1], 1) if up else np.stack([np.zeros(n_around, int), j1 + 1, j + 1], 1)
    return verts, faces


def _sphere_cap(center, R, radius, n_around, n_lat, upper: bool):
    """Hemisphere (upper: towards +R_z) with its equator ring included, pole vertex exact."""
    lats = np.linspace(0.0, 0.5 * math.pi, n_lat + 1)[:-1]  # equator .. below the pole
    sgn = 1.0 if upper else -1.0
    ang = np.linspace(0.0, 2 * math.pi, n_around, endpoint=False)
    rings = []
    for lat in lats:
        rings.append(center + radius * (math.cos(lat) * (np.cos(ang)[:, None] * R[:, 0] + np.sin(ang)[:, None] * R[:, 1]) + sgn * math.sin(lat) * R[:, 2]))
    verts = np.concatenate(rings + [(center + sgn * radius * R[:, 2])[None]])
    faces = []
    j = np.arange(n_around)
    j1 = (j + 1) % n_around
    for k in range(n_lat - 1):
        a, b = k * n_around + j, k * n_around + j1
        c, d = (k + 1) * n_around + j1, (k + 1) * n_around + j
        if upper:
            faces += [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
        else:
            faces += [np.stack([a, c, b], 1), np.stack([a, d, c], 1)]
    pole = len(verts) - 1
    last = (n_lat - 1) * n_around
    tri = np.stack([last + j, last + j1, np.full(n_around, pole)], 1)
    faces.append(tri if upper else tri[:, [0, 2, 1]])
    return verts, np.concatenate(faces)


def primitive_mesh(kind: int, p: np.ndarray, max_edge_m: float = 0.5, max_chord_m: float = 0.05):
    """Mesh of one primitive as (vertices [V,3] float64, faces [F,3] int64)."""
    if kind == BOX:
        parts = _box_mesh(p, max_edge_m)
    else:
        a, b, r = p[0:3], p[3:6], p[6]
        if kind == SPHERE:
            b = a
        R = _segment_frame(a, b)
        length = float(np.linalg.norm(b - a))
        n_around = _n_around(r, max_chord_m)
        n_along = max(1, math.ceil(length / max_edge_m))
        n_lat = max(3, n_around // 4)
        if kind == CYLINDER:
            parts = [_tube(a, R, r, length, n_around, n_along), _disc(a, R, r, n_around, up=False), _disc(b, R, r, n_around, up=True)]
        elif kind == CAPSULE:
            parts = [_sphere_cap(a, R, r, n_around, n_lat, upper=False), _sphere_cap(b, R, r, n_around, n_lat, upper=True)]
            if length > 0:
                parts.append(_tube(a, R, r, length, n_around, n_along))
        elif kind == SPHERE:
            parts = [_sphere_cap(a, R, r, n_around, n_lat, upper=False), _sphere_cap(a, R, r, n_around, n_lat, upper=True)]
        else:
            raise ValueError(f"unknown primitive kind {kind}")
    return merge_meshes(parts)


def merge_meshes(parts):
    """Concatenate (vertices, faces) pairs into one mesh."""
    verts, faces, off = [], [], 0
    for v, f in parts:
        verts.append(np.asarray(v, dtype=np.float64))
        faces.append(np.asarray(f, dtype=np.int64) + off)
        off += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(verts), np.concatenate(faces)
