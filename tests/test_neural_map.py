"""NeuralMap: hash map from numba, growth, dense latents, tri-state publication rules."""

import numpy as np
import pytest

from nbx_edge import geometry as G
from nbx_edge.cell_pooling import point_cells
from nbx_edge.neural_map import (LOGIT_SCALE, VOXEL_DECODED, VOXEL_FREE, VOXEL_UNKNOWN, NeuralMap,
                                 cull_summary, hash_lookup, latent_cell_weights, quantize_logits,
                                 quantized_threshold)


def test_hash_map_grows_and_finds_every_key():
    m = NeuralMap(5, capacity=4, dense_capacity=2)
    rng = np.random.default_rng(0)
    ijk = np.unique(rng.integers(-1000, 1000, (5000, 3)), axis=0)
    keys = G.pack_keys(ijk)
    slots = np.concatenate([m.allocate(keys[i:i + 700]) for i in range(0, len(keys), 700)])
    assert m.n_slots == len(keys) and np.array_equal(slots, np.arange(len(keys)))
    assert np.array_equal(m.slots_of(keys), slots)
    assert np.array_equal(m.allocate(keys[::-1]), slots[::-1])  # re-allocation is a lookup
    assert m.table_keys.shape[0] >= 2 * m.n_slots
    missing = G.pack_keys(np.array([[5000, 0, 0], [-5000, 1, 2]]))
    assert np.all(m.slots_of(missing) == -1)
    assert hash_lookup(m.table_keys, m.table_slots, keys[17]) == 17
    assert np.all(m.qstate[: m.n_slots] == VOXEL_UNKNOWN)


def test_dense_storage_accumulates_sum_and_count():
    m = NeuralMap(5, dense_capacity=1)
    slots = m.allocate(G.pack_keys(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]])))
    d = m.allocate_dense(slots[[0, 2]])
    assert list(d) == [0, 1] and m.dense[slots[1]] == -1
    z1 = np.random.default_rng(1).normal(size=(2, 128, 6, 6, 6)).astype(np.float32)
    z2 = np.random.default_rng(2).normal(size=(2, 128, 6, 6, 6)).astype(np.float32)
    m.accumulate(d, z1)
    m.accumulate(d[:1], z2[:1])
    assert list(m.count[:2]) == [2, 1]
    assert np.allclose(m.latent_mean(d), np.stack([(z1[0] + z2[0]) / 2, z1[1]]))
    assert list(m.dirty_dense()) == [0, 1] and list(m.dirty_dense(1)) == [0]
    # growing the dense arrays keeps the data
    more = m.allocate_dense(m.allocate(G.pack_keys(np.array([[3, 3, 3], [4, 4, 4]]))))
    assert list(more) == [2, 3] and np.allclose(m.latent_sum[0], z1[0] + z2[0])


def test_latent_cell_weights_mark_the_cells_that_hold_points():
    """numpy reference: a latent cell (4^3 encoder cells, [z,y,x]) weighs 1 if one of the crop's points
    falls in it (the encoder's own cell of the point), else the unobserved weight."""
    rng = np.random.default_rng(3)
    lo = np.array([[0.0, 0.0, 0.0], [0.9, -0.1, 1.9]], np.float32)
    hi = lo + np.float32(1.2)
    ci = rng.integers(0, 2, 400)
    pts = (lo[ci] + rng.uniform(0, 1.2, (400, 3)) * rng.uniform(0, 0.6, (400, 1))).astype(np.float32)
    pts[:2] = hi[ci[:2]]  # on the upper corner: the encoder's overflow cell, which marks nothing
    pts[2, 0] = hi[ci[2], 0]  # on the upper x face: the flat index wraps as the encoder's does
    w = latent_cell_weights(pts, ci, lo, hi, 3, np.float32(0.3))
    ref = np.full((3, 6, 6, 6), np.float32(0.3))
    cell = point_cells(pts, ci, lo, hi)
    ok = cell < 24 ** 3
    x, y, z = cell % 24, cell // 24 % 24, cell // 576
    ref[ci[ok], z[ok] // 4, y[ok] // 4, x[ok] // 4] = 1.0
    assert w.dtype == np.float32 and np.array_equal(w, ref)
    assert np.all(w[2] == np.float32(0.3)) and 0 < (w[:2] == 1).sum() < 2 * 216  # crop 2 holds no point


def test_weighted_accumulation_is_a_per_cell_weighted_mean():
    m = NeuralMap(5)
    d = m.allocate_dense(m.allocate(G.pack_keys(np.array([[0, 0, 0], [1, 0, 0]]))))
    rng = np.random.default_rng(4)
    z1, z2 = (rng.normal(size=(2, 128, 6, 6, 6)).astype(np.float32) for _ in range(2))
    w2 = np.full((2, 6, 6, 6), np.float32(0.25))
    w2[:, 0] = 1.0  # frame 2 saw only the cells at z = 0
    m.accumulate(d, z1)
    m.accumulate(d, z2, w2)
    assert list(m.count[:2]) == [2, 2] and np.array_equal(m.weight_sum[:2], 1 + w2)
    assert np.allclose(m.latent_mean(d), (z1 + 0.25 * z2) / 1.25 * (w2[:, None] < 1)
                       + (z1 + z2) / 2 * (w2[:, None] == 1), atol=1e-6)
    plain = NeuralMap(5)
    dp = plain.allocate_dense(plain.allocate(G.pack_keys(np.array([[0, 0, 0], [1, 0, 0]]))))
    ones = NeuralMap(5)
    do = ones.allocate_dense(ones.allocate(G.pack_keys(np.array([[0, 0, 0], [1, 0, 0]]))))
    for z in (z1, z2, z1):
        plain.accumulate(dp, z)
        ones.accumulate(do, z, np.ones((2, 6, 6, 6), np.float32))
    ref = plain.latent_sum[:2] / plain.count[:2].astype(np.float32)[:, None, None, None, None]
    assert np.array_equal(plain.latent_mean(dp), ref)  # weights of 1: bit for bit the plain mean
    assert np.array_equal(ones.latent_mean(do), ref)
    kept = m.compacted(np.array([False, True]))
    assert np.array_equal(kept.weight_sum[:1], m.weight_sum[1:2]) and np.array_equal(kept.latent_mean(np.array([0])),
                                                                                     m.latent_mean(d[1:]))


def test_tri_state_publication_rules():
    m = NeuralMap(5)
    k = G.pack_keys(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]))
    s = m.allocate(k)
    # frame 1: rays cross 0..3; voxel 2 held points (below threshold); voxel 3 encoded
    d = m.allocate_dense(s[3:])
    m.accumulate(d, np.zeros((1, 128, 6, 6, 6), np.float32))
    m.publish(hit_slots=s[2:], observed_slots=s)
    assert list(m.qstate[:4]) == [VOXEL_FREE, VOXEL_FREE, VOXEL_UNKNOWN, VOXEL_UNKNOWN]
    # decoding publishes voxel 3
    q = quantize_logits(np.full((1, 5, 5, 5), -4.0, np.float32))
    m.publish(m.stage(grids_idx=d, grids=q))
    assert m.qstate[3] == VOXEL_DECODED and not m.dirty[d[0]]
    # a later hit in a free voxel makes it unknown again (measured surface is never free)
    m.publish(hit_slots=s[:1], observed_slots=s)
    assert list(m.qstate[:4]) == [VOXEL_UNKNOWN, VOXEL_FREE, VOXEL_UNKNOWN, VOXEL_DECODED]
    counts = m.state_counts()
    assert counts["voxels_allocated"] == 4 and counts["voxels_decoded"] == 1 and counts["voxels_free"] == 1


def test_logit_quantization_is_conservative():
    x = np.random.default_rng(3).uniform(-40, 40, 100000).astype(np.float32)
    q = quantize_logits(x)
    back = q.astype(np.float64) / LOGIT_SCALE
    inside = np.abs(x) < 31.9
    assert np.all(back[inside] >= x[inside]) and np.all(back[inside] - x[inside] < 1.0 / LOGIT_SCALE)
    thr = np.log(0.05 / 0.95)
    tq = quantized_threshold(thr)
    assert np.all(x[q < tq] < thr)  # "free" in the quantized domain implies free in float
    bm, vm = cull_summary(np.zeros((1, 5, 5, 5), np.int8), np.array([True]), q[:125].reshape(1, 5, 5, 5),
                          np.array([True]), 1, np.int8(-128))
    assert bm[0, 0, 0, 0] == q[:125].max() == vm[0]


def test_boundary_blend_weights():
    from nbx_edge.boundary import blend

    n, e = 10, 1  # t = 0.1 m, margin 0.15 m -> own weights 0.5 (face node), 0.5 + 0.1/0.3 (next node)
    m = NeuralMap(n, band_nodes=e)
    slots = m.allocate(G.pack_keys(np.array([[0, 0, 0], [1, 0, 0]])))
    d = m.allocate_dense(slots)
    p0, p1 = 0.2, 0.8
    m.raw_ext[d[0]] = quantize_logits(np.full((1, 13, 13, 13), np.log(p0 / (1 - p0)), np.float32))[0]
    m.raw_ext[d[1]] = quantize_logits(np.full((1, 13, 13, 13), np.log(p1 / (1 - p1)), np.float32))[0]
    m.has_raw[d] = True
    out = blend(G.unpack_keys(m.dense_keys[d]), m.table_keys, m.table_slots, m.dense, m.has_raw, m.raw_ext,
                n, e, 0.1 / 0.3)
    prob = 1 / (1 + np.exp(-out.astype(np.float64) / LOGIT_SCALE))
    c = 5  # interior along y, z
    w = 0.5 + 0.1 / 0.3
    assert prob[0, 5, c, c] == pytest.approx(p0, abs=1e-3)  # interior: own value
    assert prob[0, 9, c, c] == pytest.approx(w * p0 + (1 - w) * p1, abs=1e-3)  # 0.1 m from the shared face
    assert prob[1, 0, c, c] == pytest.approx(0.5 * p0 + 0.5 * p1, abs=1e-3)  # on the face
    assert prob[1, 1, c, c] == pytest.approx(w * p1 + (1 - w) * p0, abs=1e-3)
    assert prob[0, 0, c, c] == pytest.approx(p0, abs=1e-3)  # no neighbour at x = -1: own value


def test_frame_evidence():
    """frame_evidence: a hit at the node nearest to each return (numpy reference), misses on the nodes a
    ray's segment crosses before its end node (checked against dense samples along each ray), seen only
    within the margin, all in voxels with evidence storage only, each node with its highest code;
    evidence_rows' log-odds rules, scratch and flags zero afterwards; culls; compaction keeps the evidence."""
    from nbx_edge.neural_map import (CODE_HIT, CODE_MISS, CODE_SEEN, CULL_OCCUPIED, EV_UNSEEN, evidence_rows,
                                     frame_evidence)

    n, t = 5, 0.2
    origin = np.zeros(3)
    m = NeuralMap(n)
    s = m.allocate(G.pack_keys(np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]])))
    m.allocate_evidence(s[:2])  # voxel (0,1,1) is allocated without evidence
    rng = np.random.default_rng(0)
    pts = rng.uniform([0.0, 0.0, 0.9], [2.0, 2.0, 2.1], (3000, 3))

    def flat_of(g):
        slot = m.slots_of(G.pack_keys(g // n))
        e = m.ev[np.maximum(slot, 0)]
        loc = g - (g // n) * n
        ok = (slot >= 0) & (e >= 0)
        return (((e * n + loc[:, 0]) * n + loc[:, 1]) * n + loc[:, 2])[ok], ok

    def run(returns, rays, sensor, margin):
        touched = frame_evidence(returns, rays, sensor, origin, t, n, m.table_keys, m.table_slots, m.ev,
                                 m.ev_scratch, m.ev_touched, margin, 64)
        codes = m.ev_scratch.reshape(-1).copy()
        assert np.array_equal(touched, np.flatnonzero(m.ev_touched)) and set(np.unique(np.flatnonzero(codes) //
                                                                                       n ** 3)) <= set(touched)
        return touched, codes

    for p in (pts, pts.astype(np.float32)):
        touched, codes = run(p, np.zeros((0, 3), np.float32), origin, 0.0)
        ref, ok = flat_of(np.floor((p.astype(np.float64) - origin) / t + 0.5).astype(np.int64))
        assert len(ref) > 50 and not ok.all() and np.array_equal(np.flatnonzero(codes), np.unique(ref))
        assert np.all(codes[ref] == CODE_HIT) and touched.tolist() == [0, 1]
        evidence_rows(m.evidence, m.ev_scratch, m.ev_touched, touched, 2)
        assert not m.ev_scratch.any() and not m.ev_touched.any()
    sensor = np.array([0.1, 0.1, 1.05])
    rays = rng.uniform([0.3, 0.0, 1.0], [1.9, 0.9, 1.9], (40, 3)).astype(np.float32)
    margin = 0.25
    touched, codes = run(rays[:5].astype(np.float64), rays, sensor, margin)
    hits, _ = flat_of(np.floor(rays[:5] / t + 0.5).astype(np.int64))
    assert np.all(codes[hits] == CODE_HIT)
    for r in rays[5:]:  # samples strictly inside the crossed cells: misses before the margin, seen in it
        length = np.linalg.norm(r - sensor)
        end_node = np.floor(r / t + 0.5).astype(np.int64)
        u_miss = 1.0 - (margin + 1.01 * t * 3 ** 0.5) / length  # the last sample whose cell ends before the margin
        for u, code in ((np.linspace(0.0, u_miss, 60) if u_miss > 0 else np.zeros(0), CODE_MISS),
                        (np.linspace(max(0.0, 1.0 - margin / length), 1.0, 40), CODE_SEEN)):
            g = np.floor((sensor + u[:, None] * (r - sensor)) / t + 0.5).astype(np.int64)
            f, _ = flat_of(g[np.any(g != end_node, axis=1)])
            assert np.all(codes[f] >= code)
    assert {CODE_MISS, CODE_SEEN} <= set(codes.tolist())
    staged = m.stage(touched)
    assert not m.ev_scratch.any() and not m.ev_touched.any()
    m.publish(staged)
    L = m.evidence.reshape(-1)
    assert np.all(L[codes == CODE_HIT] == 2) and np.all(L[codes == CODE_MISS] == -1) and np.all(
        L[codes == CODE_SEEN] == 0) and np.all(L[codes == 0] == EV_UNSEEN)
    assert np.all(m.voxel_max[s[:2]] == CULL_OCCUPIED) and m.voxel_max[s[2]] == CULL_OCCUPIED
    # the log-odds rules: a hit is positive whatever came before (clamped at 3x), misses go down to EV_MIN,
    # seen only ends unseen
    ev = np.array([EV_UNSEEN, -4, 5, 6, EV_UNSEEN, 3, -4, EV_UNSEEN, 1, 1], np.int8).reshape(1, 10, 1, 1)
    sc = np.array([CODE_HIT] * 4 + [CODE_MISS] * 3 + [CODE_SEEN] * 2 + [0], np.uint8).reshape(1, 10, 1, 1)
    flags = np.ones(1, np.uint8)
    ev3 = np.full((1, 10, 10, 10), 7, np.int8)
    sc3 = np.zeros((1, 10, 10, 10), np.uint8)
    ev3[0, :, 0, 0], sc3[0, :, 0, 0] = ev.ravel(), sc.ravel()
    rows = evidence_rows(ev3, sc3, flags, np.zeros(1, np.int64), 2)
    assert rows[0, :, 0, 0].tolist() == [2, 2, 6, 6, -1, 2, -4, 0, 1, 1] and not sc3.any() and not flags.any()
    assert np.all(rows[0, :, 1:] == 7)
    bm, vm = m.block_max[:3].copy(), m.voxel_max[:3].copy()  # published culls = rebuilt ones, in any batches
    m.refresh_culls(np.arange(3), batch=1)
    assert np.array_equal(bm, m.block_max[:3]) and np.array_equal(vm, m.voxel_max[:3])
    c = m.compacted(np.array([False, True, True]))
    assert c.n_ev == 1 and np.array_equal(c.evidence[c.ev[0]], m.evidence[m.ev[1]]) and c.ev[1] == -1
    assert np.array_equal(c.block_max[0], m.block_max[1])

