"""Query kernels on hand-built occupancy: tri-state, is_free vs brute force, scalar == batch, rays."""

import numpy as np
import pytest

from nbx_edge import geometry as G
from nbx_edge import queries as Q
from nbx_edge.neural_map import EV_UNSEEN, NeuralMap, frame_evidence, quantize_logits, quantized_threshold

N = 10
T = 0.1  # node spacing (voxel 1 m, 10 nodes)
THR = quantized_threshold(np.log(0.05 / 0.95))
ORIGIN = np.array([0.0, 0.0, 0.0])
MEASURED = (1.71, 1.31, 0.22)


@pytest.fixture(scope="module")
def world():
    """Voxels x in 0..3, y,z in 0..1: (0,*,*) free, (1,*,*) decoded with a box obstacle (and node
    evidence in (1,1,0)), (2,0,0) unknown (held points, never encoded, no evidence), (2,1,0) evidence
    alone, everything else absent (unknown)."""
    m = NeuralMap(N)
    free = [(0, j, k) for j in range(2) for k in range(2)]
    dec = [(1, j, k) for j in range(2) for k in range(2)]
    s_free = m.allocate(G.pack_keys(np.array(free)))
    s_dec = m.allocate(G.pack_keys(np.array(dec)))
    s_unk = m.allocate(G.pack_keys(np.array([(2, 0, 0)])))
    d = m.allocate_dense(s_dec)
    lg = np.full((4, N, N, N), -6.0, np.float32)
    lg[0, 4:7, 3:6, 5:9] = 2.0  # obstacle in (1,0,0): nodes x 1.4..1.6, y 0.3..0.5, z 0.5..0.8
    lg[3, 9, 9, 9] = 0.0  # single occupied node at (1.9, 1.9, 1.9)
    q = quantize_logits(lg)
    m.publish(m.stage(grids_idx=d, grids=q), hit_slots=s_unk, observed_slots=np.concatenate([s_free, s_dec, s_unk]))
    # a measured return at (1.71, 1.31, 0.22): its nearest node (1.7, 1.3, 0.2) is decoded free (-6); its
    # voxel (1,1,0) has evidence, every node seen (L = 0) but that one, a hit
    s_ret = m.slots_of(G.pack_keys(np.array([(1, 1, 0)])))
    m.allocate_evidence(s_ret)
    m.evidence[m.ev[s_ret]] = 0
    touched = frame_evidence(np.array([MEASURED]), np.zeros((0, 3), np.float32), np.zeros(3), ORIGIN, T, N,
                             m.table_keys, m.table_slots, m.ev, m.ev_scratch, m.ev_touched, 0.0, 64)
    m.publish(m.stage(touched))
    m.evidence[m.ev[s_ret[0]], :, :, 8:] = EV_UNSEEN  # nodes z 0.8-0.9 of that voxel: no ray reached them
    # voxel (2,1,0): returns below the update threshold, never encoded: evidence alone (nodes x < 0.5 seen
    # empty, one hit at (2.7, 1.5, 0.5), the rest unseen)
    s_ev = m.allocate(G.pack_keys(np.array([(2, 1, 0)])))
    m.allocate_evidence(s_ev)
    m.evidence[m.ev[s_ev[0]], :5] = -1
    m.evidence[m.ev[s_ev[0]], 7, 5, 5] = 2
    m.publish(hit_slots=s_ev, observed_slots=s_ev)
    m.refresh_culls(np.concatenate([s_ret, s_ev]))
    return m


def _occ(m, pts):
    return Q.occupancy_batch(m.query_arrays(), np.asarray(pts, np.float64), ORIGIN, T, N, THR)


def test_occupancy_tri_state(world):
    prob, st = _occ(world, [[0.5, 0.5, 0.5], [1.5, 0.4, 0.6], [1.2, 0.4, 0.6], [2.5, 0.5, 0.5], [7.0, 0.0, 0.0],
                            [1.9, 1.9, 1.9], [-0.3, 0.5, 0.5]])
    assert list(st) == [Q.FREE, Q.OCCUPIED, Q.FREE, Q.UNKNOWN, Q.UNKNOWN, Q.OCCUPIED, Q.UNKNOWN]
    assert prob[0] == 0.0 and np.isnan(prob[3]) and np.isnan(prob[4])
    assert prob[1] == pytest.approx(1 / (1 + np.exp(-2.0)), abs=1e-3)
    assert prob[5] == pytest.approx(0.5, abs=1e-3)
    # nearest node: 1.449 -> node 14 (occupied), 1.351 -> node 14, 1.349 -> node 13 (free)
    _, st = _occ(world, [[1.449, 0.4, 0.6], [1.351, 0.4, 0.6], [1.349, 0.4, 0.6]])
    assert list(st) == [Q.OCCUPIED, Q.OCCUPIED, Q.FREE]


def test_measured_node_is_occupied_whatever_the_net_decodes(world):
    """The node nearest to a measured return is OCCUPIED (P_occ stays the net's); its neighbours
    and the free-decoded rest of the voxel are unchanged; segments through it are blocked."""
    prob, st = _occ(world, [MEASURED, [1.7, 1.3, 0.2], [1.7, 1.3, 0.3], [1.8, 1.3, 0.2]])
    assert list(st) == [Q.OCCUPIED, Q.OCCUPIED, Q.FREE, Q.FREE]
    assert prob[0] == pytest.approx(1 / (1 + np.exp(6.0)), abs=1e-3)
    maps = world.query_arrays()
    through = (np.array([1.7, 1.3, 0.05]), np.array([1.7, 1.3, 0.45]))
    beside = (np.array([1.7, 1.1, 0.05]), np.array([1.7, 1.1, 0.45]))
    assert not Q.is_free_one(maps, *through, 0.0, False, ORIGIN, T, N, THR)
    assert Q.is_free_one(maps, *beside, 0.0, False, ORIGIN, T, N, THR)
    assert not Q.is_free_one(maps, *beside, 0.15, False, ORIGIN, T, N, THR)  # the radius reaches the node
    rng_, st = Q.ray_ranges(maps, np.array([1.7, 1.3, 0.05]), np.array([[0.0, 0.0, 1.0]]), 1.0, 0.05, ORIGIN, T, N, THR)
    assert st[0] == Q.OCCUPIED and rng_[0] == pytest.approx(0.1)  # z 0.15 is the first sample rounding to it


def test_evidence_rules(world):
    """Unseen nodes are unknown also where the net decoded them (P_occ stays the net's); in a voxel
    with evidence alone, seen nodes without a return are free, a hit is occupied, the rest unknown."""
    prob, st = _occ(world, [[1.5, 1.5, 0.85], [1.5, 1.5, 0.5], [2.2, 1.5, 0.5], [2.7, 1.5, 0.5], [2.7, 1.5, 0.3]])
    assert list(st) == [Q.UNKNOWN, Q.FREE, Q.FREE, Q.OCCUPIED, Q.UNKNOWN]
    assert prob[0] == pytest.approx(1 / (1 + np.exp(6.0)), abs=1e-3) and np.isnan(prob[2:]).all()
    maps = world.query_arrays()

    def free(a, b, r=0.0, unk=False):
        return Q.is_free_one(maps, np.array(a, float), np.array(b, float), r, unk, ORIGIN, T, N, THR)

    assert free([2.05, 1.1, 0.2], [2.35, 1.8, 0.8]) and not free([2.05, 1.1, 0.2], [2.6, 1.8, 0.8])
    assert free([2.05, 1.1, 0.2], [2.6, 1.2, 0.8], unk=True) and not free([2.6, 1.5, 0.5], [2.8, 1.5, 0.5], unk=True)
    assert not free([1.2, 1.5, 0.5], [1.8, 1.5, 0.9]) and free([1.2, 1.5, 0.5], [1.6, 1.5, 0.9], unk=True)


def _brute_is_free(m, a, b, r, unknown_is_free):
    R = r + T * np.sqrt(3) / 2
    lo = np.ceil((np.minimum(a, b) - R) / T).astype(int)
    hi = np.floor((np.maximum(a, b) + R) / T).astype(int)
    g = np.stack(np.meshgrid(*[np.arange(l, h + 1) for l, h in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    p = g * T
    d = b - a
    t = np.clip(((p - a) @ d) / max(d @ d, 1e-300), 0, 1) if d @ d > 0 else np.zeros(len(p))
    near = np.linalg.norm(p - (a + t[:, None] * d), axis=1) <= R
    _, st = _occ(m, p[near])
    bad = st == Q.OCCUPIED
    if not unknown_is_free:
        bad |= st == Q.UNKNOWN
    return not bad.any()


def test_is_free_matches_brute_force_and_batch(world):
    rng = np.random.default_rng(7)
    a = rng.uniform([-0.2, -0.2, -0.2], [2.6, 2.2, 2.2], (300, 3))
    b = a + rng.normal(size=(300, 3)) * 0.6
    b[:20] = a[:20]  # degenerate segments (points)
    segs = np.stack([a, b], 1)
    maps = world.query_arrays()
    for r in (0.0, 0.15, 0.3):
        for unk in (False, True):
            batch = Q.is_free_batch(maps, segs, r, unk, ORIGIN, T, N, THR)
            scalar = [Q.is_free_one(maps, s[0], s[1], r, unk, ORIGIN, T, N, THR) for s in segs]
            assert list(batch) == scalar
            ref = [_brute_is_free(world, s[0], s[1], r, unk) for s in segs]
            assert list(batch) == ref
            assert 0 < batch.sum() < len(segs) or unk  # the cases are not all trivial


def test_is_free_semantics(world):
    maps = world.query_arrays()

    def free(a, b, r=0.0, unk=False):
        return Q.is_free_one(maps, np.array(a, float), np.array(b, float), r, unk, ORIGIN, T, N, THR)

    assert free([0.3, 0.5, 0.5], [0.7, 0.5, 0.5])  # inside the free voxel
    assert not free([0.3, 0.5, 0.5], [0.7, 0.5, 0.5], r=0.4)  # radius reaches x < 0: unknown
    assert free([0.3, 0.5, 0.5], [0.7, 0.5, 0.5], r=0.4, unk=True)
    assert not free([1.2, 0.4, 0.6], [1.8, 0.4, 0.6])  # through the obstacle
    assert free([1.2, 0.9, 0.6], [1.8, 0.9, 0.6])  # beside it
    assert not free([1.2, 0.9, 0.6], [1.8, 0.9, 0.6], r=0.4)  # radius reaches it
    assert not free([2.2, 0.5, 0.5], [2.4, 0.5, 0.5])  # voxel with unmodelled points: unknown
    assert free([2.2, 0.5, 0.5], [2.4, 0.5, 0.5], unk=True)
    assert not free([5, 5, 5], [5, 5, 5])  # never observed
    # long segments (checked piecewise) give the brute-force answer
    for a, b in (([0.1, 0.5, 0.5], [5.0, 0.5, 0.5]), ([0.05, 0.05, 0.05], [1.95, 1.95, 1.95]),
                 ([0.2, 0.95, 0.3], [0.2, 0.95, 1.7]), ([-3.0, 0.4, 0.6], [4.0, 0.45, 0.6])):
        for r, unk in ((0.0, True), (0.2, True), (0.0, False)):
            assert free(a, b, r, unk) == _brute_is_free(world, np.array(a, float), np.array(b, float), r, unk)
    assert free([0.05, 0.5, 0.5], [0.95, 0.5, 0.5]) and free([0.05, 0.2, 0.5], [0.05, 1.8, 0.5], 0.0, True)


def test_ray_ranges(world):
    maps = world.query_arrays()
    dirs = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, 0, 1.0]])
    rng_, st = Q.ray_ranges(maps, np.array([0.5, 0.4, 0.6]), dirs, 3.0, 0.05, ORIGIN, T, N, THR)
    assert st[0] == Q.OCCUPIED and rng_[0] == pytest.approx(0.85)  # x 1.35 rounds to node 14
    assert st[1] == Q.UNKNOWN and rng_[1] == pytest.approx(1.55)  # y 1.95 -> voxel y=2: never observed
    assert st[2] == Q.UNKNOWN and rng_[2] == pytest.approx(0.55)
    rng_, st = Q.ray_ranges(maps, np.array([0.5, 0.4, 0.6]), dirs[3:], 1.0, 0.05, ORIGIN, T, N, THR)
    assert st[0] == Q.FREE and rng_[0] == pytest.approx(1.0)


def test_misses_clear_the_net_only_when_asked():
    """evidence_clears_net_misses k: a decoded-occupied node whose evidence is <= -k reads FREE (and the
    cull agrees with the node states); at 0 (default) the net's occupied stands whatever the misses."""
    for k, expect in ((0, [Q.OCCUPIED, Q.OCCUPIED, Q.OCCUPIED]), (2, [Q.FREE, Q.OCCUPIED, Q.OCCUPIED])):
        m = NeuralMap(N, clears_net_misses=k)
        s = m.allocate(G.pack_keys(np.array([(0, 0, 0)])))
        d = m.allocate_dense(s)
        m.allocate_evidence(s)
        ev = m.evidence[m.ev[s[0]]]
        ev[:] = 0
        ev[2, 2, 2], ev[3, 3, 3], ev[4, 4, 4] = -2, -1, 2
        m.publish(m.stage(grids_idx=d, grids=quantize_logits(np.full((1, N, N, N), 3.0, np.float32))),
                  observed_slots=s)
        _, st = _occ(m, [[0.2, 0.2, 0.2], [0.3, 0.3, 0.3], [0.4, 0.4, 0.4]])
        assert st.tolist() == expect
        maps = m.query_arrays()
        seg = (np.array([0.2, 0.2, 0.2]), np.array([0.2, 0.2, 0.2]))
        assert Q.is_free_one(maps, *seg, 0.0, False, ORIGIN, T, N, THR) == (k == 2)
