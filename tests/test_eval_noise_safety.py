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


@pytest.fixture(scope="module")
def sim_seq():
    from nbx_edge.eval.sequences import sim_sequence

    return sim_sequence(7, 12)


def test_points_in_front_are_observed_free_and_hidden_segments_are_not(sim_seq):
    from nbx_edge.eval.safety import hidden_segments, observed_free, points_on_camera_rays

    rng = np.random.default_rng(0)
    front = points_on_camera_rays(sim_seq, 300, (0.1, 0.5), rng)
    assert front.shape == (300, 3) and observed_free(sim_seq, front).all()
    behind = points_on_camera_rays(sim_seq, 300, (0.3, 0.8), rng, behind=True)
    assert observed_free(sim_seq, behind).mean() < 0.5  # most space behind a surface is seen by no frame
    segs = hidden_segments(sim_seq, 200, rng)
    assert segs.shape == (200, 2, 3) and np.allclose(np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1), 0.1)
    for p in (segs[:, 0], segs[:, 1], segs.mean(1)):
        assert not observed_free(sim_seq, p).any()


def test_thin_pieces_are_the_observed_thin_primitives(sim_seq):
    from nbx_edge.eval.safety import THIN_MAX_DIAMETER_M, thin_blocked_share, thin_pieces

    pieces, lengths = thin_pieces(sim_seq)
    thin = [t for t in sim_seq.scene.thin_structures if t.diameter_m < THIN_MAX_DIAMETER_M]
    assert len(pieces) > 10 and np.all(lengths <= 0.1 + 1e-9) and np.all(lengths > 0)
    # every piece lies on the axis of one of those primitives
    for a, b in pieces[:: max(1, len(pieces) // 20)]:
        on = [np.linalg.norm(np.cross(t.b - t.a, a - t.a)) / np.linalg.norm(t.b - t.a) < 1e-9 and
              np.linalg.norm(np.cross(t.b - t.a, b - t.a)) / np.linalg.norm(t.b - t.a) < 1e-9 for t in thin]
        assert any(on)
    assert thin_blocked_share(np.ones(len(pieces), bool), lengths) == pytest.approx(1.0)
    half = np.arange(len(pieces)) % 2 == 0
    assert thin_blocked_share(half, lengths) == pytest.approx(lengths[half].sum() / lengths.sum())
    assert thin_pieces(type(sim_seq)(**{**vars(sim_seq), "scene": None})) is None
