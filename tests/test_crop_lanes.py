"""Crop-parallel lanes (Nets.load(crop_parallel=True), the default with threads > 1): each worker takes
contiguous crop groups through the encoder's sparse stage and 12^3/6^3 graph, the fusion net and the
decoder on its own 1-thread sessions. They must give exactly the floats of the intra-op-threaded batch
path, for any batch size and crop order, and a failure in one lane must surface as an error, not a
hang."""

from __future__ import annotations

import numpy as np
import pytest

from nbx_edge import nets as rt
from tools.export import calib


@pytest.fixture(scope="module")
def pair(random_models_dir):
    """(lanes, batch): the same INT8 models with and without crop lanes."""
    lanes = rt.Nets.load(random_models_dir, "int8", threads=2)
    batch = rt.Nets.load(random_models_dir, "int8", threads=2, crop_parallel=False)
    assert len(lanes._lanes) == 2 and not batch._lanes
    return lanes, batch


def _frame(seed: int):
    f = calib.crops_of_frame(next(iter(calib.synthetic_frames(1, seed=seed, n_points=9000)))[1], threshold=0.0)
    return f.points, f.crop_index, f.crop_lo, f.crop_hi


def test_crop_groups_are_contiguous_balanced_and_never_empty():
    assert rt.crop_groups(np.ones(7), 2) == [(0, 4), (4, 7)]
    assert rt.crop_groups(np.ones(1), 2) == [(0, 1)]
    assert rt.crop_groups([100, 1, 1, 1], 2) == [(0, 1), (1, 4)]
    assert rt.crop_groups([1, 1, 1, 100], 2) == [(0, 3), (3, 4)]
    assert rt.crop_groups([5, 5], 4) == [(0, 1), (1, 2)]
    for seed in range(20):
        w = np.random.default_rng(seed).uniform(0.1, 10, 9)
        g = rt.crop_groups(w, 3)
        assert g[0][0] == 0 and g[-1][1] == 9 and all(a < b for a, b in g)
        assert all(g[k][1] == g[k + 1][0] for k in range(len(g) - 1))


@pytest.mark.parametrize("n_crops", [1, 2, 3, 7])
def test_lanes_give_the_batch_path_floats(pair, n_crops):
    lanes, batch = pair
    pts, ci, lo, hi = _frame(3)
    assert lo.shape[0] >= 7
    keep = ci < n_crops
    args = (pts[keep], ci[keep], lo[:n_crops], hi[:n_crops])
    lat = batch.encode(*args)
    assert np.array_equal(lanes.encode(*args), lat)
    fused = batch.fuse(lat)
    assert np.array_equal(lanes.fuse(lat), fused)
    qlo = lo[:n_crops] + np.float32(0.1)
    grid = batch.decode_grid(fused, lo[:n_crops], hi[:n_crops], qlo)
    assert grid.shape == (n_crops, 25, 25, 25)
    assert np.array_equal(lanes.decode_grid(fused, lo[:n_crops], hi[:n_crops], qlo), grid)
    q = np.random.default_rng(n_crops).uniform(lo[:n_crops, None], hi[:n_crops, None], (n_crops, 500, 3))
    q = q.astype(np.float32)
    assert np.array_equal(lanes.decode_points(fused, lo[:n_crops], hi[:n_crops], q),
                          batch.decode_points(fused, lo[:n_crops], hi[:n_crops], q))


def test_lanes_take_crops_in_any_order_and_crops_without_points(pair):
    """Points need not come crop-major; a crop with no point encodes as in the batch path."""
    lanes, batch = pair
    pts, ci, lo, hi = _frame(4)
    keep = ci != 2                                              # crop 2 gets no points
    perm = np.random.default_rng(0).permutation(int(keep.sum()))
    p, c = pts[keep][perm], ci[keep][perm]
    want = batch.encode(p, c, lo, hi)
    assert np.array_equal(lanes.encode(p, c, lo, hi), want)
    assert np.array_equal(want, batch.encode(pts[keep], ci[keep], lo, hi))


def test_a_failing_lane_raises_and_the_nets_keep_working(pair, monkeypatch):
    lanes, batch = pair
    pts, ci, lo, hi = _frame(5)
    fused = batch.fuse(batch.encode(pts, ci, lo, hi))
    qlo = lo + np.float32(0.1)
    calls = []
    real = rt.Nets._volume_cl

    def failing(self, z, box=None, lane=None):
        calls.append(lane)
        if lane is self._lanes[1]:
            raise RuntimeError("lane 1 broke")
        return real(self, z, box, lane)

    monkeypatch.setattr(rt.Nets, "_volume_cl", failing)
    with pytest.raises(RuntimeError, match="lane 1 broke"):
        lanes.decode_grid(fused, lo, hi, qlo)
    assert len(calls) == 2
    monkeypatch.setattr(rt.Nets, "_volume_cl", real)
    assert np.array_equal(lanes.decode_grid(fused, lo, hi, qlo), batch.decode_grid(fused, lo, hi, qlo))
