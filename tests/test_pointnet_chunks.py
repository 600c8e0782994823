"""The encoder's PointNet over row chunks (Nets._pointnet: 1-thread block sessions per worker, chunks cut
at segment boundaries, pooling inside the workers) gives exactly the floats of the single-session path
(whole arrays through each block, the plan pooled as one chunk between) and of 2-intra-op-thread
sessions."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from nbx_edge import cell_pooling as cp
from nbx_edge import nets as rt
from tools.export import calib


@pytest.fixture(scope="module")
def nets2():
    return rt.Nets.load(None, "int8", threads=2)


def _plans():
    """Shared-cell plans of synthetic box-room frames: lattice crops (overlaps merged into shared
    segments), then the same with every other crop moved 13 mm along x (its cells no longer align with
    its neighbours': a point feeds several segments, fewer unique points than rows)."""
    plans = []
    for _, p in calib.synthetic_frames(2, seed=2, n_points=8000):
        f = calib.crops_of_frame(p, threshold=0.0)
        plans.append(cp.pooling_plan(f.points, f.crop_index, f.crop_lo, f.crop_hi))
        shift = np.float32([0.013, 0, 0]) * (np.arange(len(f.crop_lo)) % 2)[:, None].astype(np.float32)
        lo, hi = f.crop_lo + shift, f.crop_hi + shift
        keep = np.all((f.points >= lo[f.crop_index]) & (f.points <= hi[f.crop_index]), axis=1)
        plans.append(cp.pooling_plan(f.points[keep], f.crop_index[keep], lo, hi))
    return plans


def _single_session(blocks, plan):
    whole = cp.RowChunk(0, len(plan.row_point), plan.seg_start)
    rows = np.arange(len(plan.row_point), dtype=np.int64)
    net = blocks[0].run(None, {"points": plan.points})[0]
    for i, block in enumerate(blocks[1:]):
        net = block.run(None, {"x": cp.pool_concat_chunk(net, plan.row_point if i == 0 else rows, whole)})[0]
    return net


def _two_thread_blocks(nets):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    files = nets.manifest["graphs"][nets.precision]
    return [ort.InferenceSession(str(nets.model_dir / files[g]), so, providers=["CPUExecutionProvider"])
            for g in rt.POINTNET_GRAPHS]


def test_row_chunks_cut_whole_segments():
    plan = _plans()[0]
    n_rows = plan.row_point.shape[0]
    for rows in (1, 97, 1000, n_rows, n_rows + 5):
        chunks = cp.row_chunks(plan, rows)
        assert chunks[0].r0 == 0 and chunks[-1].r1 == n_rows
        assert all(a.r1 == b.r0 for a, b in zip(chunks[:-1], chunks[1:]))
        starts = set(plan.seg_start.tolist())
        for c in chunks:
            assert c.r0 in starts and c.r1 in starts and c.r1 > c.r0
            np.testing.assert_array_equal(c.seg_start + c.r0, plan.seg_start[(plan.seg_start >= c.r0) & (plan.seg_start <= c.r1)])
            assert c.r1 - c.r0 < rows + np.diff(plan.seg_start).max()     # a chunk ends at its first boundary >= rows
    assert len(cp.row_chunks(plan, n_rows + 5)) == 1


def test_chunked_pointnet_equals_single_session_exactly(nets2):
    assert len(nets2._pn_s) == 2
    plans = _plans()
    assert plans[1].points.shape[0] < plans[1].row_point.shape[0]              # a point in several segments
    assert all((p.row_point != np.arange(p.row_point.shape[0])).any() for p in plans)   # rows by segment
    old = _two_thread_blocks(nets2)
    for plan in plans:
        n_rows = plan.row_point.shape[0]
        want = _single_session(nets2._pn_s[0], plan)
        np.testing.assert_array_equal(_single_session(old, plan), want)        # 2 intra-op threads: same floats
        for rows in (333, 1000, n_rows + 1):                                   # ragged chunks, several; one chunk
            n_chunks = len(cp.row_chunks(plan, rows))
            assert (n_chunks > 2) == (rows < n_rows)
            np.testing.assert_array_equal(nets2._pointnet(plan, rows), want)


def test_encode_two_workers_equals_one(nets2):
    nets1 = rt.Nets.load(None, "int8", threads=1)
    assert len(nets1._pn_s) == 1
    for _, p in calib.synthetic_frames(2, seed=5, n_points=12000):
        f = calib.crops_of_frame(p, threshold=0.0)
        args = (f.points, f.crop_index, f.crop_lo, f.crop_hi)
        np.testing.assert_array_equal(nets2.feature_grid(*args), nets1.feature_grid(*args))
        np.testing.assert_array_equal(nets2.encode(*args), nets1.encode(*args))
    lo = np.zeros((2, 3), np.float32)                                          # no points: no rows at all
    empty = (np.zeros((0, 3), np.float32), np.zeros(0, np.int64), lo, lo + 1.2)
    np.testing.assert_array_equal(nets2.encode(*empty), nets1.encode(*empty))
