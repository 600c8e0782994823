"""The encoder's numba pooling (nbx_edge.cell_pooling): the plan's segments are exactly the
reference's (crop, cell) point multisets, shared between crops only where identical, and the
shared encode equals the unshared one and torch's encoder (boundary points, real frames)."""

from __future__ import annotations

import collections

import numpy as np
import pytest
import torch

from nbx_edge import cell_pooling as cp
from nbx_edge import nets as rt
from tools.export import calib, nets_torch as nt


def _slots_reference(points, crop_index, crop_lo, crop_hi):
    """(crop, cell) -> sorted tuple of coordinate triples, cells from torch's reference binning."""
    cells = nt.Encoder.point_cells(*(torch.from_numpy(a) for a in (points, crop_index, crop_lo, crop_hi))).numpy()
    slots = collections.defaultdict(list)
    for p, b, c in zip(points.tolist(), crop_index.tolist(), cells.tolist()):
        slots[(b, c)].append(tuple(p))
    return {k: tuple(sorted(v)) for k, v in slots.items()}


def _segments(plan):
    pts = plan.points[plan.row_point].tolist()
    return [tuple(sorted(tuple(p) for p in pts[a:b])) for a, b in zip(plan.seg_start[:-1], plan.seg_start[1:])]


def _check_plan(points, crop_index, crop_lo, crop_hi):
    ref = _slots_reference(points, crop_index, crop_lo, crop_hi)
    for share in (False, True):
        plan = cp.pooling_plan(points, crop_index, crop_lo, crop_hi, share=share)
        segs = _segments(plan)
        if share:      # one segment per distinct point multiset, each unique point once
            assert sorted(segs) == sorted(set(ref.values()))
            assert len(plan.points) == len({tuple(p) for p in points.tolist()})
        else:          # one segment per occupied (crop, cell), every input row once
            assert sorted(segs) == sorted(ref.values()) and len(plan.row_point) == len(points)
        fed = {(int(k) // cp.N_CELLS, int(k) % cp.N_CELLS): segs[s] for k, s in zip(plan.grid_cell, plan.grid_seg)}
        assert fed == {k: v for k, v in ref.items() if k[1] < cp.N_CELLS}     # the overflow cell feeds no grid cell
    return plan                                                                # the shared one


def _boundary_frame():
    """Two overlapping crops 1 m apart (x) and a third above, points on 5 cm cell faces, on the crops'
    faces (pn == 0 and pn == 1: x wraps into the next row, z == hi is the overflow cell), random
    points and one cell of 80 points; every point is fed to every crop that contains it."""
    rng = np.random.default_rng(3)
    lo = np.float32([[-0.1, -0.1, -0.1], [0.9, -0.1, -0.1], [-0.1, 0.9, -0.1]])
    hi = lo + np.float32(1.2)
    grid = np.arange(-0.1, 2.15, 0.05, dtype=np.float32)
    face = rng.choice(grid, (600, 3)).astype(np.float32)
    face[:100, 0] = np.float32(1.1)          # crop 0's upper x face (pn_x == 1 there) = inside crop 1
    face[100:150, 2] = np.float32(1.1)       # upper z face: cell > 24^3 -> overflow cell
    face[150:200, 0] = np.float32(0.9)       # crop 1's lower x face
    dense = (np.float32([1.0, 0.5, 0.5]) + rng.uniform(0.001, 0.049, (80, 3))).astype(np.float32)  # one cell, 2 crops
    pts = np.concatenate([face, rng.uniform(-0.1, 2.1, (1500, 3)).astype(np.float32), dense,
                          face[:40]])        # exact duplicates
    inside = (pts[:, None, :] >= lo[None]) & (pts[:, None, :] <= hi[None])
    pi, ci = np.nonzero(inside.all(-1))
    return pts[pi], ci.astype(np.int64), lo, hi


def test_plan_on_boundary_points_matches_reference_cells():
    pts, ci, lo, hi = _boundary_frame()
    plan = _check_plan(pts, ci, lo, hi)
    assert len(plan.row_point) < len(pts)            # the overlap is shared


def test_plan_on_real_frame_shares_most_points(golden):
    fc = calib.crops_of_frame(golden["f1_points_world"])
    plan = _check_plan(fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi)
    assert len(plan.row_point) < 0.75 * len(fc.points)


def test_pool_concat_and_mean_grid_against_numpy():
    pts, ci, lo, hi = _boundary_frame()
    plan = cp.pooling_plan(pts, ci, lo, hi)
    net = np.random.default_rng(0).standard_normal((len(plan.points), 32)).astype(np.float32)
    chunks = cp.row_chunks(plan, 97)  # the runtime's chunked path, whole segments per chunk
    x = np.concatenate([cp.pool_concat_chunk(net, plan.row_point[c.r0:c.r1], c) for c in chunks])
    rows = net[plan.row_point]
    seg = np.repeat(np.arange(len(plan.seg_start) - 1), np.diff(plan.seg_start))
    seg_max = np.full((len(plan.seg_start) - 1, 32), -np.inf, np.float32)
    np.maximum.at(seg_max, seg, rows)
    np.testing.assert_array_equal(x, np.concatenate([rows, seg_max[seg]], axis=1))
    again = [cp.pool_concat_chunk(x[c.r0:c.r1, :32], np.arange(c.r1 - c.r0, dtype=np.int64), c) for c in chunks]
    np.testing.assert_array_equal(np.concatenate(again), x)
    grid = cp.mean_grid(rows, plan).reshape(len(lo), 32, -1)
    seg_sum = np.zeros((len(plan.seg_start) - 1, 32), np.float64)
    np.add.at(seg_sum, seg, rows)
    mean = seg_sum / np.diff(plan.seg_start)[:, None]
    want = np.zeros((len(lo), cp.N_CELLS, 32))
    want.reshape(-1, 32)[plan.grid_cell] = mean[plan.grid_seg]
    np.testing.assert_allclose(grid, want.transpose(0, 2, 1), atol=1e-6)


@pytest.fixture(scope="module")
def golden_fp32(golden_models_dir):
    return rt.Nets.load(golden_models_dir, "fp32", threads=2)


def _torch_latents(golden_dir, pts, ci, lo, hi):
    encoder, _ = nt.load_backbone(golden_dir / "backbone_random.pt")
    with torch.no_grad():
        return encoder(*(torch.from_numpy(a) for a in (pts, ci, lo, hi))).numpy()


def test_shared_encode_equals_unshared_and_torch_on_boundary_points(golden_fp32, golden_dir):
    pts, ci, lo, hi = _boundary_frame()
    shared = golden_fp32.encode(pts, ci, lo, hi)
    unshared = golden_fp32.encode(pts, ci, lo, hi, share_cells=False)
    np.testing.assert_allclose(shared, unshared, atol=1e-5)
    np.testing.assert_allclose(shared, _torch_latents(golden_dir, pts, ci, lo, hi), atol=5e-5)


def test_shared_encode_equals_unshared_on_real_frames(golden_fp32, golden):
    for k in range(3):
        fc = calib.crops_of_frame(golden[f"f{k}_points_world"])
        args = (fc.points, fc.crop_index, fc.crop_lo, fc.crop_hi)
        np.testing.assert_allclose(golden_fp32.feature_grid(*args), golden_fp32.feature_grid(*args, share_cells=False),
                                   atol=1e-6)
        np.testing.assert_allclose(golden_fp32.encode(*args), golden_fp32.encode(*args, share_cells=False), atol=1e-5)


def test_encode_without_points_is_the_empty_grid(golden_fp32):
    lo = np.zeros((2, 3), np.float32)
    lat = golden_fp32.encode(np.zeros((0, 3), np.float32), np.zeros(0, np.int64), lo, lo + 1.2)
    empty = golden_fp32.encode_grid(np.zeros((2, 32, 24, 24, 24), np.float32))
    np.testing.assert_array_equal(lat, empty)
