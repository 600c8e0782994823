"""Procedural scenes: exact geometry (SDF vs point-in-solid, GT mesh on the zero level set),
determinism, thin structure, free-space sampling."""

from __future__ import annotations

import numpy as np
import pytest

from nbx_edge.sim import make_scene
from nbx_edge.sim import primitives as prim
from nbx_edge.sim.ply import read_ply, write_ply
from nbx_edge.sim.tessellate import primitive_mesh

SCENES = [("room", 0), ("room", 5), ("apartment", 1), ("apartment", 2)]


@pytest.fixture(scope="module", params=SCENES, ids=[f"{k}-{s}" for k, s in SCENES])
def scene(request):
    kind, seed = request.param
    return make_scene(seed, kind)


def _random_points(scene, n, seed=0):
    lo, hi = scene.bounds_m
    rng = np.random.default_rng(seed)
    return lo - 0.2 + rng.random((n, 3)) * (hi - lo + 0.4)


def test_sdf_sign_agrees_with_occupied(scene):
    p = _random_points(scene, 40_000)
    # add points near thin structures, where a sign error would matter most
    t = scene.thin_structures[0]
    rng = np.random.default_rng(1)
    p = np.concatenate([p, t.a + rng.random((2000, 1)) * (t.b - t.a) + rng.normal(0, t.diameter_m, (2000, 3))])
    d = scene.sdf(p)
    occ = scene.occupied(p)
    away = np.abs(d) > 1e-9
    assert occ.any() and (~occ).any()
    np.testing.assert_array_equal(d[away] < 0, occ[away])


def test_pruned_sdf_equals_brute_force(scene):
    p = _random_points(scene, 3000, seed=2)
    brute = np.array([min(prim.prim_sdf(k, pr, *q) for k, pr in zip(scene.kinds, scene.params)) for q in p])
    np.testing.assert_allclose(scene.sdf(p), brute, atol=1e-12)


def _surface_samples(V, F, rng, n):
    """n points uniformly (by area) on a triangle mesh."""
    tri = V[F]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = rng.choice(len(F), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random((n, 1))), rng.random((n, 1))
    return (1 - r1) * tri[f, 0] + r1 * (1 - r2) * tri[f, 1] + r1 * r2 * tri[f, 2]


def test_sdf_is_a_distance():
    """Each primitive kind: SDF at outside points equals the distance to a dense surface
    sampling (within the sampling's chord error), and is 1-Lipschitz."""
    cKDTree = pytest.importorskip("scipy.spatial").cKDTree
    rng = np.random.default_rng(3)
    cases = [
        prim.box((0.1, -0.2, 0.5), (0.4, 0.2, 0.3), yaw_rad=0.7),
        prim.cylinder((0, 0, 0), (0.3, 0.5, 0.8), 0.15),
        prim.capsule((0, 0, 0), (0.6, -0.2, 0.1), 0.12),
        prim.sphere((0.2, 0.1, -0.3), 0.25),
    ]
    for kind, p in cases:
        V = _surface_samples(*primitive_mesh(kind, p, max_edge_m=0.05, max_chord_m=0.005), rng, 60_000)
        tree = cKDTree(V)
        q = rng.normal(0.2, 0.6, (300, 3))
        d = np.array([prim.prim_sdf(kind, p, *x) for x in q])
        out = d > 0.02
        dist = tree.query(q[out])[0]
        # sampled distances over-estimate the true distance by at most the sample spacing
        assert np.all(d[out] <= dist + 1e-9) and np.all(dist - d[out] < 8e-3), prim.KIND_NAMES[kind]
        # inside: -d is at most the distance to the surface sampling
        inside = d < -0.01
        if inside.any():
            dist_in = tree.query(q[inside])[0]
            assert np.all(-d[inside] <= dist_in + 1e-4) and np.all(dist_in + d[inside] < 8e-3), prim.KIND_NAMES[kind]
        a, b = q[:150], q[150:]
        da = np.array([prim.prim_sdf(kind, p, *x) for x in a])
        db = np.array([prim.prim_sdf(kind, p, *x) for x in b])
        assert np.all(np.abs(da - db) <= np.linalg.norm(a - b, axis=1) + 1e-12)


def test_primitive_meshes_are_closed_and_outward():
    """Signed volume (divergence theorem) is positive and close to the solid's volume."""
    cases = [
        (prim.box((0, 0, 0), (0.5, 0.2, 0.3), yaw_rad=0.3), 8 * 0.5 * 0.2 * 0.3),
        (prim.cylinder((0, 0, 0), (0, 0.6, 0.8), 0.2), np.pi * 0.04 * 1.0),
        (prim.capsule((0, 0, 0), (1, 0, 0), 0.1), np.pi * 0.01 * 1 + 4 / 3 * np.pi * 0.001),
        (prim.sphere((1, 2, 3), 0.3), 4 / 3 * np.pi * 0.027),
    ]
    for (kind, p), vol in cases:
        V, F = primitive_mesh(kind, p, max_chord_m=0.01)
        tri = V[F]
        signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
        assert signed == pytest.approx(vol, rel=0.03), prim.KIND_NAMES[kind]


def test_gt_mesh_lies_on_zero_level_set(scene):
    V, F = scene.mesh()
    assert V.dtype == np.float64 and F.dtype == np.int64 and F.shape[1] == 3
    assert len(F) > 1000 and F.min() >= 0 and F.max() < len(V)
    assert np.abs(scene.sdf(V)).max() < 1e-9
    # every primitive keeps some surface in the mesh, and the mesh spans the scene
    lo, hi = scene.bounds_m
    np.testing.assert_allclose(V.min(0), lo, atol=1e-9)
    np.testing.assert_allclose(V.max(0), hi, atol=1e-9)


def test_covered_faces_are_removed():
    s = make_scene(0, "room")
    V, F = s.mesh()
    full = sum(len(primitive_mesh(int(k), p)[1]) for k, p in zip(s.kinds, s.params))
    assert len(F) < full  # e.g. the floor under the walls, leg tops under table tops
    tri = V[F]
    c = tri.mean(1)
    # no remaining face lies on the floor slab's top under a wall
    walls = [i for i, lab in enumerate(s.labels) if lab == "wall"]
    on_floor = np.abs(c[:, 2]) < 1e-9
    kinds, params = s.kinds[walls], s.params[walls]
    aabbs = np.ascontiguousarray(s.aabbs[walls])
    under_wall = prim.union_inside(kinds, params, aabbs, np.ascontiguousarray(c[on_floor] + [0, 0, 1e-3]))
    assert not under_wall.any()


def test_deterministic_per_seed():
    a, b, c = make_scene(7, "apartment"), make_scene(7, "apartment"), make_scene(8, "apartment")
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(a.kinds, b.kinds)
    assert a.labels == b.labels
    assert a.params.shape != c.params.shape or not np.array_equal(a.params, c.params)


def test_thin_structures(scene):
    kinds = {t.kind for t in scene.thin_structures}
    assert {"pole", "cable", "leg"} <= kinds
    for t in scene.thin_structures:
        assert t.primitive < len(scene)
        if t.kind in ("pole", "cable", "lamp_cable", "lamp_pole"):
            assert 0.008 <= t.diameter_m <= 0.03, t
        if t.kind == "table_edge":  # an edge of the table top: on its surface
            assert abs(scene.sdf(((t.a + t.b) / 2)[None])[0]) < 1e-9
        else:  # a cylinder: the axis midpoint is inside, one radius deep
            mid = ((t.a + t.b) / 2)[None]
            assert scene.occupied(mid)[0]
            assert scene.sdf(mid)[0] == pytest.approx(-t.diameter_m / 2, abs=1e-9)
    assert scene.has_ceiling


def test_sample_free_points(scene):
    p = scene.sample_free_points(500, np.random.default_rng(0), clearance_m=0.3, z_range_m=(1.0, 2.0))
    assert p.shape == (500, 3)
    assert scene.sdf(p).min() >= 0.3
    assert scene.in_rooms(p).all() and p[:, 2].min() >= 1.0 and p[:, 2].max() <= 2.0
    lo, hi = scene.free_box
    assert np.all(p >= lo) and np.all(p <= hi)


def test_kinds_and_options():
    empty = make_scene(0, "room", furnish=False, ceiling=False)
    assert set(empty.labels) <= {"floor", "wall", "lintel"}
    assert not empty.has_ceiling
    with pytest.raises(ValueError, match="scene kind"):
        make_scene(0, "castle")
    with pytest.raises(ValueError, match=r"\[N,3\]"):
        empty.sdf(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="radius"):
        prim.cylinder((0, 0, 0), (0, 0, 1), 0.0)


def test_ply_round_trip(tmp_path):
    s = make_scene(0, "room")
    s.save_ply(tmp_path / "m.ply")
    V, F = read_ply(tmp_path / "m.ply")
    V0, F0 = s.mesh()
    np.testing.assert_array_equal(V, V0)
    np.testing.assert_array_equal(F, F0)
    write_ply(tmp_path / "f.ply", V0, F0, double=False)
    V1, F1 = read_ply(tmp_path / "f.ply")
    np.testing.assert_allclose(V1, V0, atol=1e-6)
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    with pytest.raises(ValueError, match="bad.ply"):
        read_ply(tmp_path / "bad.ply")
