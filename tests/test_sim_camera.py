"""Virtual depth camera: rendered pixels back-project onto the scene surface, first-hit
correctness, sensor model (noise within its sigma, range holes, grazing dropouts), determinism."""

from __future__ import annotations

import numpy as np
import pytest

from nbx_edge.intrinsics import REALSENSE_D435, Intrinsics
from nbx_edge.sim import DepthCamera, make_flight, make_scene
from nbx_edge.sim.trajectory import body_cam_transform


@pytest.fixture(scope="module")
def world():
    scene = make_scene(1, "apartment")
    flight = make_flight(scene, seed=1, duration_s=6.0)
    return scene, flight.T_world_cam[::45]


def _backproject(depth_m, K: Intrinsics, T):
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float64)
    pts = np.stack([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], axis=1)
    return pts @ T[:3, :3].T + T[:3, 3], (v, u)


def test_exact_depth_lies_on_the_surface_and_is_the_first_hit(world):
    scene, poses = world
    cam = DepthCamera()
    rng = np.random.default_rng(0)
    for T in poses:
        d = cam.render_exact(scene, T)
        assert d.dtype == np.float32 and d.shape == (480, 640)
        assert (d > 0).mean() > 0.95  # indoors, almost every ray hits something
        pts, _ = _backproject(d, cam.intrinsics, T)
        assert np.abs(scene.sdf(pts)).max() < 1e-5  # float32 depth rounding only
        # the segment from the camera to the hit crosses no solid
        sub = pts[rng.choice(len(pts), 3000, replace=False)]
        s = np.linspace(0.02, 0.98, 25)[:, None, None]
        along = T[:3, 3] + s * (sub - T[:3, 3])
        assert not scene.occupied(along.reshape(-1, 3)).any()


def test_camera_agrees_with_world_frame_ray_casting(world):
    """The camera's tiled, camera-frame kernels and Scene.first_hit (world frame, AABB culling,
    independent ray-primitive code) give the same depth."""
    scene, poses = world
    cam = DepthCamera()
    K = cam.intrinsics
    rng = np.random.default_rng(4)
    for T in poses[:4]:
        d = cam.render_exact(scene, T)
        v, u = rng.integers(0, K.height, 4000), rng.integers(0, K.width, 4000)
        rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(len(u))], axis=1)
        dirs = rays @ T[:3, :3].T
        t = scene.first_hit(np.broadcast_to(T[:3, 3], dirs.shape), dirs)
        z = t / np.linalg.norm(rays, axis=1)  # distance along the unit ray -> depth
        hit = np.isfinite(z)
        np.testing.assert_array_equal(hit, d[v, u] > 0)
        np.testing.assert_allclose(d[v, u][hit], z[hit], rtol=1e-6, atol=1e-6)


def test_tile_culling_and_threading_match_brute_force(world):
    scene, poses = world
    tiled, flat, serial = DepthCamera(tile_px=16), DepthCamera(tile_px=640), DepthCamera(parallel=False, tile_px=8)
    for T in poses[:3]:
        d = tiled.render_exact(scene, T)
        np.testing.assert_array_equal(d, flat.render_exact(scene, T))
        np.testing.assert_array_equal(d, serial.render_exact(scene, T))
        a = tiled.render(scene, T, rng=np.random.default_rng(1))
        np.testing.assert_array_equal(a, serial.render(scene, T, rng=np.random.default_rng(1)))


def test_sensor_noise_within_sigma_and_growing_with_depth(world):
    scene, poses = world
    cam = DepthCamera(seed=3, dropout_prob=0.0)
    exact_all, noisy_all = [], []
    for T in poses:
        exact = cam.render_exact(scene, T)
        noisy = cam.render(scene, T)
        assert noisy.dtype == np.uint16 and noisy.shape == exact.shape
        ok = noisy > 0
        assert np.all(exact[ok] > 0)  # no return from nowhere
        exact_all.append(exact[ok].astype(np.float64))
        noisy_all.append(noisy[ok] / 1000.0)
    z, zn = np.concatenate(exact_all), np.concatenate(noisy_all)
    err = zn - z
    fb = cam.intrinsics.fx * cam.baseline_m
    quant = z**2 / fb * cam.disparity_step_px / 2 + 0.0005 + 1e-3  # disparity step, mm rounding
    assert np.mean(np.abs(err) <= 5 * cam.sigma_m(z) + quant) > 0.999
    assert abs(np.mean(err)) < 0.003
    near, far = np.abs(err[z < 1.5]), np.abs(err[z > 3.0])
    assert len(near) > 1000 and len(far) > 1000
    assert np.std(err[z > 3.0]) > 3 * np.std(err[z < 1.5])


def test_range_limits_leave_holes(world):
    scene, poses = world
    cam = DepthCamera(depth_min_m=0.8, depth_max_m=2.5, seed=0)
    T = poses[2]
    exact = cam.render_exact(scene, T)
    noisy = cam.render(scene, T)
    assert noisy.max() <= 2500 and noisy[noisy > 0].min() >= 800
    assert np.all(noisy[exact > 2.7] == 0)
    assert np.all(noisy[(exact > 0) & (exact < 0.7)] == 0)
    assert (noisy > 0).any()


def test_grazing_angles_drop_out():
    """Looking 45 deg down into an empty room: floor pixels seen beyond grazing_max_deg are
    holes, those well below grazing_start_deg are (mostly) kept."""
    scene = make_scene(0, "room", furnish=False)
    lo, hi = scene.free_box
    T = body_cam_transform(camera_pitch_deg=45.0, camera_offset_m=(0, 0, 0))  # body level, facing +x
    T[:3, 3] = [lo[0] + 0.5, (lo[1] + hi[1]) / 2, 1.2]
    cam = DepthCamera(grazing_start_deg=50.0, grazing_max_deg=60.0, dropout_prob=0.0, depth_max_m=20.0)
    exact = cam.render_exact(scene, T)
    noisy = cam.render(scene, T)
    pts, (v, u) = _backproject(exact, cam.intrinsics, T)
    floor = np.abs(pts[:, 2]) < 1e-4
    ray = pts[floor] - T[:3, 3]
    incidence = np.degrees(np.arccos(np.abs(ray[:, 2]) / np.linalg.norm(ray, axis=1)))
    kept = noisy[v[floor], u[floor]] > 0
    assert (incidence > 60.0).sum() > 1000 and not kept[incidence > 60.5].any()
    assert kept[incidence < 45.0].mean() > 0.99


def test_deterministic_per_seed(world):
    scene, poses = world
    a, b, c = DepthCamera(seed=5), DepthCamera(seed=5), DepthCamera(seed=6)
    fa = [a.render(scene, T) for T in poses[:2]]
    fb = [b.render(scene, T) for T in poses[:2]]
    np.testing.assert_array_equal(fa[0], fb[0])
    np.testing.assert_array_equal(fa[1], fb[1])
    assert not np.array_equal(fa[0], c.render(scene, poses[0]))
    r1 = DepthCamera(seed=0).render(scene, poses[0], rng=np.random.default_rng(9))
    r2 = DepthCamera(seed=1).render(scene, poses[0], rng=np.random.default_rng(9))
    np.testing.assert_array_equal(r1, r2)


def test_presets_and_custom_intrinsics(world):
    scene, poses = world
    d = DepthCamera(REALSENSE_D435).render(scene, poses[0])
    assert d.shape == (480, 640)
    small = Intrinsics(160, 120, 131.25, 131.25, 79.5, 59.5)
    cam = DepthCamera(small)
    e = cam.render_exact(scene, poses[0])
    assert e.shape == (120, 160)
    pts, _ = _backproject(e, small, poses[0])
    assert np.abs(scene.sdf(pts)).max() < 1e-5


def test_bad_arguments(world):
    scene, _ = world
    with pytest.raises(ValueError, match="T_world_cam"):
        DepthCamera().render(scene, np.eye(3))
    with pytest.raises(ValueError, match="depth_max_m"):
        DepthCamera(depth_min_m=2.0, depth_max_m=1.0)
    with pytest.raises(ValueError, match="dropout_prob"):
        DepthCamera(dropout_prob=1.5)
