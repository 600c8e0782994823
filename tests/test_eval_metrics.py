"""Reconstruction metrics on meshes with known answers."""

import numpy as np
import pytest

from nbx_edge.eval.metrics import floor_mask, recall_loss, sample_surface, surface_distance, surface_metrics


def plane(z=0.0, size=4.0, n=9):
    """Square [0,size]^2 at height z, triangulated on an n x n vertex grid."""
    g = np.linspace(0.0, size, n)
    x, y = np.meshgrid(g, g, indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]
    i = i.ravel()
    F = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return V, F


def cube(lo=0.0, hi=1.0):
    V = np.array([[x, y, z] for x in (lo, hi) for y in (lo, hi) for z in (lo, hi)], dtype=float)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F


def metrics(pred, gt, n=20000, floor=None):
    pp, _ = sample_surface(*pred, n, seed=1)
    gp, gn = sample_surface(*gt, n, seed=2)
    is_floor = np.zeros(len(gp), bool) if floor is None else floor(gp, gn)
    return surface_metrics(pred, pp, gt, gp, is_floor)


def test_sample_surface_is_uniform_by_area_and_on_the_mesh():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 5], [3, 0, 5], [0, 3, 5]], float)
    F = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 4.5
    p, n = sample_surface(V, F, 100_000, seed=0)
    assert abs(np.mean(p[:, 2] == 5.0) - 0.9) < 0.01
    assert np.allclose(np.abs(n[:, 2]), 1.0)
    assert np.all(p[:, :2] >= -1e-12) and np.all(p[:, 0] + p[:, 1] <= np.where(p[:, 2] == 5, 3, 1) + 1e-9)
    q, _ = sample_surface(V, F, 1000, seed=0)
    assert np.array_equal(q, sample_surface(V, F, 1000, seed=0)[0])


def test_surface_distance_is_exact_point_to_triangle():
    V, F = cube()
    d = surface_distance(np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 3.0], [2.0, 2.0, 0.5]]), V, F)
    assert np.allclose(d, [0.5, 2.0, np.sqrt(2)], atol=1e-6)


@pytest.mark.parametrize("shift", [0.02, 0.08])
def test_plane_vs_shifted_plane(shift):
    m = metrics(plane(shift), plane(0.0))
    assert m["accuracy_m"] == pytest.approx(shift, abs=1e-5)
    assert m["completeness_m"] == pytest.approx(shift, abs=1e-5)
    assert m["recall"] == (1.0 if shift < 0.05 else 0.0)


def test_cube_vs_itself_is_perfect():
    m = metrics(cube(), cube())
    assert m["accuracy_m"] < 1e-6 and m["completeness_m"] < 1e-6
    assert m["recall"] == 1.0 and m["recall_no_floor"] == 1.0


def test_missing_half_lowers_completeness_and_recall_not_accuracy():
    # prediction covers x in [0, 2] of a 4 m x 4 m plane
    V, F = plane(0.0)
    half = (V, F[np.all(V[F][:, :, 0] <= 2.0, axis=1)])
    m = metrics(half, (V, F))
    assert m["accuracy_m"] < 1e-6
    assert m["recall"] == pytest.approx(2.05 / 4, abs=0.01)  # x < 2 + the 5 cm band
    assert m["completeness_m"] == pytest.approx(0.5, abs=0.01)  # half the samples at mean distance 1 m


def test_recall_without_floor_ignores_the_floor():
    # GT: floor plane z=0 (x,y in [0,4]) + a cube standing on it; prediction: the cube only
    fv, ff = plane(0.0)
    cv, cf = cube(1.0, 2.0)
    gt = (np.concatenate([fv, cv]), np.concatenate([ff, cf + len(fv)]))
    m = metrics((cv, cf), gt, floor=lambda p, n: floor_mask(p, n, up_axis=2, floor_height_m=0.0))
    assert m["recall_no_floor"] > 0.99  # the cube's bottom face at z=1 is above the floor band
    assert m["recall"] < 0.6


def test_empty_prediction_and_bad_input():
    gp, _ = sample_surface(*cube(), 100, seed=0)
    m = surface_metrics((np.zeros((0, 3)), np.zeros((0, 3), int)), np.zeros((0, 3)), cube(), gp, np.zeros(100, bool))
    assert m["recall"] == 0.0 and m["accuracy_m"] is None
    with pytest.raises(ValueError, match="gt_is_floor"):
        surface_metrics(cube(), gp, cube(), gp, np.zeros(3, bool))


def test_recall_loss_splits_the_misses_by_map_state():
    # prediction covers x in [0, 2] of a 4 m plane; the GT samples beyond x = 2.05 are missed
    V, F = plane(0.0)
    half = (V, F[np.all(V[F][:, :, 0] <= 2.0, axis=1)])
    pp, _ = sample_surface(*half, 20000, seed=1)
    gp, _ = sample_surface(V, F, 20000, seed=2)
    x = gp[:, 0]
    prob = np.where(x < 3.0, 0.9, np.where(x < 3.5, 0.2, np.nan))  # occupied / hole / never decoded
    prob[x < 1.0] = np.nan  # unknown where the surface is hit does not count as a miss
    m = surface_metrics(half, pp, (V, F), gp, np.zeros(len(gp), bool), map_prob=prob, tau_occ=0.7)
    loss = m["recall_loss"]
    missed = x >= 2.05
    assert loss == pytest.approx({"unknown": np.mean(missed & (x >= 3.5)), "decoded_free": np.mean((x >= 3.0) & (x < 3.5)),
                                  "decoded_occupied": np.mean(missed & (x < 3.0))}, abs=1e-3)
    assert sum(loss.values()) == pytest.approx(1.0 - m["recall"], abs=1e-12)
    assert "recall_loss" not in surface_metrics(half, pp, (V, F), gp, np.zeros(len(gp), bool))
    empty = surface_metrics((np.zeros((0, 3)), np.zeros((0, 3), int)), np.zeros((0, 3)), (V, F), gp,
                            np.zeros(len(gp), bool), map_prob=prob, tau_occ=0.7)
    assert sum(empty["recall_loss"].values()) == pytest.approx(1.0)
    assert recall_loss(np.ones(3, bool), np.array([0.0, 0.69, 0.7]), 0.7) == pytest.approx(
        {"unknown": 0.0, "decoded_free": 2 / 3, "decoded_occupied": 1 / 3})  # observed-empty voxels (P 0) are free
    with pytest.raises(ValueError, match="map_prob must have shape"):
        recall_loss(np.ones(3, bool), np.zeros(2), 0.7)
    with pytest.raises(ValueError, match="go together"):
        surface_metrics(half, pp, (V, F), gp, np.zeros(len(gp), bool), map_prob=prob)
