"""Pose noise protocol and planner-safety bookkeeping."""

import numpy as np
import pytest

from nbx_edge.eval.noise import horizontal_axes, perturb_poses
from nbx_edge.eval.safety import safety_rates
from nbx_edge.frames import make_transform, quat_to_rotation


def poses(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([make_transform(quat_to_rotation(rng.normal(size=4)), rng.normal(size=3)) for _ in range(n)])


@pytest.mark.parametrize("up", [1, 2])
def test_translation_noise_is_horizontal_gaussian_and_shared(up):
    T = poses()
    a = perturb_poses(T, 0.05, up_axis=up, seed=3)
    d = a[:, :3, 3] - T[:, :3, 3]
    h = list(horizontal_axes(up))
    assert np.all(d[:, up] == 0.0)
    assert np.allclose(d[:, h].std(axis=0), 0.05, rtol=0.06) and np.all(np.abs(d[:, h].mean(axis=0)) < 0.004)
    assert np.array_equal(a[:, :3, :3], T[:, :3, :3])
    assert np.array_equal(a, perturb_poses(T, 0.05, up_axis=up, seed=3))         # every method: same poses
    b = perturb_poses(T, 0.075, up_axis=up, seed=3)
    assert np.allclose(b[:, :3, 3] - T[:, :3, 3], 1.5 * d)                        # common random numbers
    assert np.array_equal(perturb_poses(T, 0.0, up_axis=up, seed=3), T)
    assert not np.allclose(perturb_poses(T, 0.05, up_axis=up, seed=4), a)


def test_yaw_noise_rotates_about_up_through_the_camera():
    T = poses(200)
    a = perturb_poses(T, 0.0, up_axis=1, seed=0, sigma_yaw_deg=5.0)
    assert np.array_equal(a[:, :3, 3], T[:, :3, 3])
    up = np.array([0.0, 1.0, 0.0])
    # the camera axes' components along up are unchanged, the rotations differ
    assert np.allclose(up @ a[:, :3, :3], up @ T[:, :3, :3])
    assert not np.allclose(a[:, :3, :3], T[:, :3, :3])
    with pytest.raises(ValueError):
        perturb_poses(T, -0.1, up_axis=1, seed=0)


def test_safety_rates_counts():
    clearance = {0.0: np.array([-0.1, 0.0, 0.5, 0.5]), 0.2: np.array([0.1, 0.3, 0.3, 0.3])}
    free = {0.0: np.array([True, False, True, False]), 0.2: np.array([False, True, True, True])}
    s = safety_rates(free, clearance)
    r0, r2 = s["by_radius"]["0"], s["by_radius"]["0.2"]
    assert (r0["false_free_rate"], r0["false_blocked_rate"]) == (0.5, 0.5)     # 2 collide, 2 free
    assert (r2["false_free_rate"], r2["false_blocked_rate"]) == (0.0, 0.0)     # 1 collides, 3 free
    assert s["false_free_rate"] == pytest.approx(1 / 3) and s["false_blocked_rate"] == pytest.approx(1 / 5)
