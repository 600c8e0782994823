"""The sparse 24^3 U-Net stage (nbx_edge.sparse_stage) against the dense torch stage (nets_torch)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nbx_edge import nets as rt
from nbx_edge import sparse_stage as ss
from tools.export import calib, nets_torch as nt
from tools.export.onnx_graphs import SparseConv24Graph

G = ss.GRID


def _torch_gemms(encoder):
    stage = encoder.unet3d.encoders[0].basic_module
    graphs = [SparseConv24Graph(stage.SingleConv1), SparseConv24Graph(stage.SingleConv2)]
    return [lambda t, g=g: g(torch.from_numpy(t)).detach().numpy() for g in graphs]


def _dense_pooled(encoder, grid):
    with torch.no_grad():
        return torch.nn.functional.max_pool3d(encoder.unet3d.encoders[0].basic_module(torch.from_numpy(grid)), 2).numpy()


def _rel(a, b) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


def _edge_case_grids(rng) -> np.ndarray:
    """[7,32,24,24,24]: empty, one cell, the 8 corners + border faces, 2.5%, 30%, fully dense, and a
    sparse crop with large values (different statistics per crop)."""
    masks = np.zeros((7, G, G, G), bool)
    masks[1, 11, 5, 17] = True
    for z in (0, G - 1):
        for y in (0, G - 1):
            for x in (0, G - 1):
                masks[2, z, y, x] = True
    masks[2, 0, 7:9, 3] = masks[2, 12, G - 1, :2] = masks[2, 5:7, 3, G - 1] = True
    masks[3] = rng.random((G, G, G)) < 0.025
    masks[4] = rng.random((G, G, G)) < 0.3
    masks[5] = True
    masks[6] = rng.random((G, G, G)) < 0.01
    scale = np.array([1, 2, 1, 1, 0.5, 1, 40], np.float32)[:, None, None, None, None]
    grid = rng.standard_normal((7, 32, G, G, G)).astype(np.float32) * masks[:, None] * scale
    grid[3] += 0.3 * masks[3][None]                       # nonzero means
    return grid.astype(np.float32)


@pytest.fixture(scope="module")
def encoder():
    return nt.random_backbone(3)[0]


def test_sparse_stage_equals_dense_torch_on_edge_cases(encoder):
    grid = _edge_case_grids(np.random.default_rng(0))
    ref = _dense_pooled(encoder, grid)
    keys, x = ss.active_cells(grid)
    got = ss.pooled_stage(keys, x, len(grid), *_torch_gemms(encoder))
    assert got.shape == (7, 32, 12, 12, 12) and got.dtype == np.float32
    for b in range(len(grid)):
        assert _rel(got[b], ref[b]) < 1e-5, (b, _rel(got[b], ref[b]))
    # each crop alone gives the same as in the batch (statistics are per crop)
    for b in (0, 2, 6):
        k1, x1 = ss.active_cells(grid[b:b + 1])
        one = ss.pooled_stage(k1, x1, 1, *_torch_gemms(encoder))
        np.testing.assert_allclose(one[0], got[b], rtol=0, atol=1e-6 * max(1.0, np.abs(got[b]).max()))
    # a folder exported before the tap-major GEMMs (taps [T, 27*32]) gives the same floats
    legacy = [lambda t, f=f: np.ascontiguousarray(f(t).transpose(1, 0, 2).reshape(t.shape[0], -1))
              for f in _torch_gemms(encoder)]
    assert np.array_equal(ss.pooled_stage(keys, x, len(grid), *legacy), got)


def test_rulebook_dilations_and_background_counts():
    rng = np.random.default_rng(1)
    occ = rng.random((3, G, G, G)) < [[[[0.0]]], [[[0.02]]], [[[0.2]]]]
    occ[1, 0, 0, 0] = occ[1, G - 1, 3, G - 1] = True
    keys = np.flatnonzero(occ.reshape(3, -1).reshape(-1))
    book = ss.rulebook(keys, 3)

    def dilate(m):
        p = np.pad(m, ((0, 0), (1, 1), (1, 1), (1, 1)))
        out = np.zeros_like(m)
        for dz in range(3):
            for dy in range(3):
                for dx in range(3):
                    out |= p[:, dz:dz + G, dy:dy + G, dx:dx + G]
        return out

    d1, d2 = dilate(occ), dilate(dilate(occ))
    np.testing.assert_array_equal(book.cells1, np.flatnonzero(d1.reshape(-1)))
    np.testing.assert_array_equal(book.cells2, np.flatnonzero(d2.reshape(-1)))
    np.testing.assert_array_equal(book.map2 >= 0, d2.reshape(-1))
    assert book.idx1.shape == (len(book.cells1) + 27 * 3, 27) and book.idx2.shape == (len(book.cells2) + 125 * 3, 27)
    np.testing.assert_array_equal(book.n_bg1.sum(axis=1) + d1.reshape(3, -1).sum(axis=1), ss.N_CELLS)
    assert book.n_bg1.min() >= 0      # the empty crop: every cell of each class is background
    assert book.n_bg1[0].tolist() == [float(a * b * c) for a in (1, 22, 1) for b in (1, 22, 1) for c in (1, 22, 1)]
    # a border cell's out-of-bounds taps read the zero row (table1 = [K | B | zero])
    zero1 = len(keys) + 3
    first = book.idx1[0]                      # crop 1's cell (0, 0, 0) is the first D1 cell
    assert book.cells1[0] == ss.N_CELLS and (first == zero1).sum() == 27 - 8


def test_bad_keys_raise_clear_errors():
    with pytest.raises(ValueError, match="distinct"):
        ss.rulebook(np.array([3, 3]), 1)
    with pytest.raises(ValueError, match="keys: expected a 1-D array in 0..13823"):
        ss.rulebook(np.array([ss.N_CELLS]), 1)
    with pytest.raises(ValueError, match=r"x: expected \[2, C\]"):
        ss.pooled_stage(np.array([0, 1]), np.zeros((3, 32), np.float32), 1, None, None)


def test_ort_stage_matches_torch_on_random_grids(random_models_dir):
    """The exported encoder_conv24 graphs + numba == the dense torch stage of the same weights."""
    nets = rt.Nets.load(random_models_dir, "fp32")
    encoder = nt.random_backbone(0)[0]                    # the weights random_models_dir was exported from
    grid = _edge_case_grids(np.random.default_rng(2))
    got, ref = nets.pooled_grid(grid), _dense_pooled(encoder, grid)
    for b in range(len(grid)):
        assert _rel(got[b], ref[b]) < 1e-5, (b, _rel(got[b], ref[b]))
    with torch.no_grad():
        lat = encoder.unet3d(torch.from_numpy(grid)).numpy()
    assert _rel(nets.encode_grid(grid), lat) < 1e-5


def test_encode_from_points_equals_encode_of_the_dense_grid(random_models_dir):
    """Nets.encode (occupied cells straight from the pooling plan) == encode_grid(feature_grid)."""
    nets = rt.Nets.load(random_models_dir, "fp32")
    _, pts = next(calib.synthetic_frames(1, seed=11, n_points=6000))
    fc = calib.crops_of_frame(pts, max_crops=5)
    args = (fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi)
    lat = nets.encode(*args)
    assert _rel(lat, nets.encode_grid(nets.feature_grid(*args))) < 1e-6


@pytest.fixture(scope="module")
def bundled():
    """(torch Encoder, fp32 Nets) of models/default (trained weights)."""
    return nt.load_backbone(rt.default_model_dir() / "checkpoints" / "backbone.pt")[0], rt.Nets.load(None, "fp32")


def _check_frames(bundled, frames):
    encoder, nets = bundled
    for fc in frames:
        with torch.no_grad():
            ref = encoder(*(torch.from_numpy(a) for a in (fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi))).numpy()
        got = nets.encode(fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi)
        for b in range(len(ref)):
            assert _rel(got[b], ref[b]) < 1e-5, (b, _rel(got[b], ref[b]))


def test_encode_matches_dense_torch_on_synthetic_frames_with_bundled_models(bundled):
    _check_frames(bundled, [calib.crops_of_frame(p, max_crops=4) for _, p in calib.synthetic_frames(2, seed=5, n_points=8000)])


def test_encode_matches_dense_torch_on_redwood_frames_with_bundled_models(bundled, redwood_dir):
    ids = calib.frame_ids_in(redwood_dir)
    _check_frames(bundled, [calib.crops_of_frame(p) for _, p in calib.redwood_frames(redwood_dir, ids[120:360:120])])
