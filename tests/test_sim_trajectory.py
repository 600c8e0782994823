"""MAV flights: collision-free with the requested clearance, realistic speeds and yaw rates,
consistent camera/body streams, determinism per seed."""

from __future__ import annotations

import numpy as np
import pytest

from nbx_edge.sim import make_flight, make_scene
from nbx_edge.sim.trajectory import body_cam_transform

CASES = [("room", 3), ("apartment", 4)]


@pytest.fixture(scope="module", params=CASES, ids=[f"{k}-{s}" for k, s in CASES])
def flown(request):
    kind, seed = request.param
    scene = make_scene(seed, kind)
    return scene, make_flight(scene, seed=seed, duration_s=15.0, speed_mps=1.5, clearance_m=0.35)


def _yaw(T):
    return np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))


def test_clearance_height_and_rooms(flown):
    scene, f = flown
    p = f.T_world_body[:, :3, 3]
    assert scene.sdf(p).min() >= 0.35
    assert scene.in_rooms(p).all()
    assert p[:, 2].min() >= 1.0 - 1e-9 and p[:, 2].max() <= 2.0 + 1e-9
    assert scene.sdf(f.T_world_cam[:, :3, 3]).min() > 0.2
    # it goes somewhere: covers more than a few metres, through doors into other rooms
    assert np.linalg.norm(np.diff(p, axis=0), axis=1).sum() > 8.0
    visited = {k for k, (lo, hi) in enumerate(scene.rooms) if np.any(np.all((p[:, :2] > lo) & (p[:, :2] < hi), axis=1))}
    assert len(visited) >= min(2, len(scene.rooms))


def test_speeds_accelerations_and_yaw_rates(flown):
    _, f = flown
    dt = np.diff(f.body_stamps_s)
    p = f.T_world_body[:, :3, 3]
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt
    assert v.max() <= 1.5 * 1.05 and v.mean() > 0.5
    assert v[:3].max() < 0.1  # starts in hover
    yaw_rate = np.degrees(np.abs(np.diff(_yaw(f.T_world_body)))) / dt
    assert yaw_rate.max() < 60.0
    assert np.degrees(np.ptp(_yaw(f.T_world_body))) > 45.0  # it does yaw
    tilt = np.degrees(np.arccos(np.clip(f.T_world_body[:, 2, 2], -1, 1)))
    assert tilt.max() < 20.0


def test_streams_rates_and_consistency(flown):
    _, f = flown
    assert len(f.camera_stamps_s) == len(f.T_world_cam) and len(f.body_stamps_s) == len(f.T_world_body)
    np.testing.assert_allclose(np.diff(f.body_stamps_s), 0.01, atol=1e-9)
    np.testing.assert_allclose(np.diff(f.camera_stamps_s), 1 / 30, atol=1.01e-3)  # on a 1 ms grid
    for T in (f.T_world_cam, f.T_world_body):
        R = T[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    # camera poses are body poses (interpolated at the camera stamps) times T_body_cam
    for i in range(0, len(f.camera_stamps_s), 37):
        T = f.camera_pose_at(f.camera_stamps_s[i])
        np.testing.assert_allclose(T, f.T_world_cam[i], atol=2e-3)
    # pose_at reproduces the body samples
    for i in (0, 17, len(f.body_stamps_s) - 1):
        np.testing.assert_allclose(f.pose_at(f.body_stamps_s[i]), f.T_world_body[i], atol=1e-12)
    with pytest.raises(ValueError, match="outside"):
        f.pose_at(f.body_stamps_s[-1] + 1.0)


def test_camera_mounting():
    T = body_cam_transform(camera_pitch_deg=10.0, camera_offset_m=(0.1, 0.0, 0.0))
    z_cam = T[:3, 2]  # optical axis in FLU: forward, 10 deg down
    np.testing.assert_allclose(z_cam, [np.cos(np.radians(10)), 0, -np.sin(np.radians(10))], atol=1e-12)
    np.testing.assert_allclose(T[:3, 0], [0, -1, 0], atol=1e-12)  # image x = body right
    np.testing.assert_allclose(T[:3, 3], [0.1, 0, 0])


def test_deterministic_per_seed():
    scene = make_scene(3, "room")
    a = make_flight(scene, seed=11, duration_s=5.0)
    b = make_flight(scene, seed=11, duration_s=5.0)
    c = make_flight(scene, seed=12, duration_s=5.0)
    np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
    np.testing.assert_array_equal(a.T_world_body, b.T_world_body)
    assert not np.allclose(a.T_world_body[-1], c.T_world_body[-1])


def test_bad_arguments():
    scene = make_scene(3, "room")
    with pytest.raises(ValueError, match="speed_mps"):
        make_flight(scene, seed=0, speed_mps=0.0)
    with pytest.raises(ValueError, match="camera_time_offset_s"):
        make_flight(scene, seed=0, camera_time_offset_s=0.5)
