"""Numba geometry vs plain numpy references (and the golden frames when ../shared is present)."""

import numpy as np
import pytest

from nbx_edge import geometry as G


def _ref_bin(points, origin, vs, d_in, thr):
    """Plain numpy: every voxel whose input volume (float32 bounds, inclusive) holds > thr*N points."""
    ijk_min = np.floor((points.min(0) - origin) / vs).astype(int) - 2
    ijk_max = np.floor((points.max(0) - origin) / vs).astype(int) + 2
    grid = np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(ijk_min, ijk_max)], indexing="ij"), -1)
    ijk = grid.reshape(-1, 3)
    _, _, lo, hi = G.crop_bounds(ijk, origin, vs, d_in)
    out = {}
    for b in range(len(ijk)):
        inside = np.flatnonzero(np.all((points >= lo[b]) & (points <= hi[b]), axis=1))
        if len(inside) > thr * len(points):
            out[tuple(ijk[b])] = inside
    return out


@pytest.mark.parametrize("vs, d_in, origin", [(1.0, 1.2, (0.0, 0.0, 0.0)), (0.5, 0.7, (0.13, -2.2, 5.01)),
                                              (1.0, 1.0, (-0.5, 0.25, 0.0))])
def test_binning_matches_numpy_reference(vs, d_in, origin):
    rng = np.random.default_rng(3)
    pts = rng.uniform(-2.3, 2.9, (3000, 3)).astype(np.float32)
    # points exactly on voxel faces / input-volume faces must be handled like the reference
    _, _, lo, hi = G.crop_bounds(np.array([[0, 0, 0], [1, -1, 2]]), origin, vs, d_in)
    pts[:4] = np.array([lo[0], hi[0], lo[1], hi[1]], np.float32)
    pts[4:8, 1] = lo[0, 1]
    o = np.asarray(origin, np.float64)
    for thr in (0.0, 0.01, 0.05):
        keys, pidx, cidx, counts, all_keys, all_counts = G.bin_points(pts, o, vs, d_in, thr)
        ref = _ref_bin(pts, o, vs, d_in, thr)
        got_ijk = [tuple(v) for v in G.unpack_keys(keys)]
        assert got_ijk == sorted(ref)  # ascending key = x slowest, z fastest
        for b, v in enumerate(got_ijk):
            assert np.array_equal(pidx[cidx == b], ref[v])  # original point order kept
            assert counts[b] == len(ref[v])
        assert np.all(np.diff(cidx) >= 0)
    # every point feeds 1..8 voxels with thr 0
    keys, pidx, *_ = G.bin_points(pts, o, vs, d_in, 0.0)
    per_point = np.bincount(pidx, minlength=len(pts))
    assert per_point.min() >= 1 and per_point.max() <= 8


def test_threshold_is_strictly_greater():
    pts = np.array([[0.5, 0.5, 0.5]] * 5 + [[10.5, 10.5, 10.5]] * 95, np.float32)
    keys, *_ = G.bin_points(pts, np.zeros(3), 1.0, 1.2, 0.05)  # 5 points = exactly 5%: not encoded
    assert [tuple(v) for v in G.unpack_keys(keys)] == [(10, 10, 10)]


def test_key_packing_round_trip_and_order():
    ijk = np.array([[-5, 3, 7], [0, 0, 0], [G.MAX_INDEX, -G.KEY_OFFSET, 1], [1, -1, 0]])
    keys = G.pack_keys(ijk)
    assert np.array_equal(G.unpack_keys(keys), ijk)
    order = np.argsort(keys)
    assert [tuple(v) for v in ijk[order]] == sorted(tuple(v) for v in ijk)


def test_depth_to_points_numpy_reference():
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 4000, (48, 64)).astype(np.uint16)
    depth[::7] = 0
    pix = G.valid_pixels(depth, 1000.0, 0.2, 3.0)
    v, u = np.divmod(pix, 64)
    z = depth.astype(np.float32) / np.float32(1000.0)
    mask = (z > np.float32(0.2)) & (z < np.float32(3.0))
    assert np.array_equal(pix, np.flatnonzero(mask.ravel()))
    pc = G.depth_points(depth, pix, 1000.0, 50.0, 52.0, 31.5, 23.5, np.eye(4))
    zz = z.ravel()[pix].astype(np.float64)
    ref = np.stack([(u - 31.5) * zz / 50.0, (v - 23.5) * zz / 52.0, zz], 1)
    assert np.allclose(pc, ref, rtol=0, atol=1e-12)
    dm = (depth.astype(np.float32) / 1000).astype(np.float32)
    dm[0, 0] = np.nan
    assert np.array_equal(G.valid_pixels(dm, 1.0, 0.2, 3.0), pix[pix != 0])


def test_sampling_is_seeded_uniform_and_distinct():
    a = G.sample_without_replacement(10000, 500, 42)
    assert np.array_equal(a, G.sample_without_replacement(10000, 500, 42))
    assert not np.array_equal(a, G.sample_without_replacement(10000, 500, 43))
    assert len(np.unique(a)) == 500 and a.min() >= 0 and a.max() < 10000
    hist = np.bincount(np.concatenate([G.sample_without_replacement(100, 50, s) for s in range(400)]), minlength=100)
    assert hist.min() > 150 and hist.max() < 250  # each index drawn ~200 times of 400
    assert G.sample_count(12345, 0.05) == 617


def test_transform_points():
    rng = np.random.default_rng(1)
    from nbx_edge.frames import make_transform, quat_to_rotation

    T = make_transform(quat_to_rotation(rng.normal(size=4)), rng.normal(size=3))
    p = rng.normal(size=(100, 3))
    ref = p @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(G.transform_points_f64(T, p), ref, atol=1e-12)
    assert np.allclose(G.transform_points_f32(T, p), ref.astype(np.float32), atol=1e-6)


def test_carve_rays_matches_dense_sampling():
    rng = np.random.default_rng(5)
    origin = np.array([0.3, -0.2, 0.1])
    sensor = np.array([0.45, 0.52, 0.61])
    pts = (sensor + rng.normal(size=(200, 3)) * 2.0).astype(np.float32)
    keys = G.carve_rays(pts, sensor, origin, 0.5, 1000)
    got = set(map(tuple, G.unpack_keys(keys)))
    t = np.linspace(0, 1, 4001)[:, None]
    dense = set()
    for p in pts.astype(np.float64):
        q = sensor + t * (p - sensor)
        dense |= set(map(tuple, np.floor((q - origin) / 0.5).astype(int)))
    assert dense <= got  # every voxel the segments cross is carved
    assert len(got - dense) <= 2  # (grazing corners only)
    assert np.all(np.diff(keys) > 0)
    # rays crossing many voxels (twice each): the key set is rebuilt as it grows and stays duplicate-free
    far = sensor + np.array([[40.0, 3.0, 1.0], [-30.0, 20.0, 5.0], [40.0, 3.0, 1.0], [-30.0, 20.0, 5.0]])
    keys = G.carve_rays(far.astype(np.float32), sensor, origin, 0.02, 10000)
    assert len(keys) > 4 * 1024 and np.all(np.diff(keys) > 0)


def test_golden_points_and_crops(golden):
    z = golden
    for K in range(3):
        d = z[f"f{K}_depth_u16"]
        pix = G.valid_pixels(d, 1000.0, 0.0, 3.0)
        assert len(pix) == z[f"f{K}_n_points_full"]
        pc = G.depth_points(d, pix[z[f"f{K}_sample_idx"]], 1000.0, 525.0, 525.0, 319.5, 239.5, np.eye(4))
        assert np.allclose(pc, z[f"f{K}_points_cam"], atol=1e-6)
        P = z[f"f{K}_points_world"]
        keys, pidx, cidx, *_ = G.bin_points(P, z["scene_lb"].astype(np.float64), 1.0, 1.2, 0.05)
        ijk = G.unpack_keys(keys)
        flat = ijk[:, 0] * 25 + ijk[:, 1] * 5 + ijk[:, 2]
        assert np.array_equal(flat, z[f"f{K}_encoded_crops"])
        qlo, qhi, ilo, ihi = G.crop_bounds(ijk, z["scene_lb"], 1.0, 1.2)
        assert np.array_equal(ilo, z["all_input_vol"][flat, 0]) and np.array_equal(ihi, z["all_input_vol"][flat, 1])
        assert np.array_equal(qlo, z["all_query_vol"][flat, 0])
        for J in range(3):
            if z[f"c{J}_encoded_in_frames"][K]:
                b = int(np.flatnonzero(flat == z[f"c{J}_crop_index"])[0])
                assert np.array_equal(P[pidx[cidx == b]], z[f"c{J}_f{K}_points"])


def test_depth_points_and_their_voxel_keys():
    """depth_points with a pose == the camera points moved by it; voxel_keys_of_points == numpy's
    unique cube keys (also for points in random order, where its consecutive-key shortcut rarely applies)."""
    rng = np.random.default_rng(2)
    depth = rng.integers(300, 2900, (60, 80)).astype(np.uint16)
    from nbx_edge.frames import make_transform, quat_to_rotation

    T = make_transform(quat_to_rotation(rng.normal(size=4)), rng.normal(size=3))
    origin = np.array([0.1, -0.3, 0.2])
    pix = G.valid_pixels(depth, 1000.0, 0.0, 3.0)
    pts = G.depth_points(depth, pix, 1000.0, 60.0, 60.0, 39.5, 29.5, T)
    pc = G.depth_points(depth, pix, 1000.0, 60.0, 60.0, 39.5, 29.5, np.eye(4))
    assert np.allclose(pts, pc @ T[:3, :3].T + T[:3, 3], rtol=0, atol=1e-12)
    for p in (pts, pts[rng.permutation(len(pts))], pts.astype(np.float32)):
        for size in (0.5, 0.05):
            ijk = np.floor((p.astype(np.float64) - origin) / size).astype(np.int64)
            ref = np.unique(G.pack_keys(ijk))
            assert np.array_equal(G.voxel_keys_of_points(p, origin, size), ref)
    assert len(ref) > 2000
