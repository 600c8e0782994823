"""Edge end to end on simulated depth frames with real exported nets (onnxruntime) and numba."""

import threading
import time

import numpy as np
import pytest

from nbx_edge import Edge, EdgeConfig
from nbx_edge.edge import FREE, OCCUPIED, UNKNOWN
from nbx_edge.frames import R_ENU_NED, make_transform
from nbx_edge import geometry as G
from nbx_edge.mapfile import MapFileError

N_FRAMES = 3


@pytest.fixture(scope="module")
def sim():
    from nbx_edge.sim import DepthCamera, make_flight, make_scene, simulate_frames

    scene = make_scene(seed=0, kind="room")
    flight = make_flight(scene, seed=0, duration_s=2.0, camera_rate_hz=3.0)
    cam = DepthCamera(seed=0)
    frames = list(simulate_frames(scene, flight, cam))[:N_FRAMES]
    return scene, cam.intrinsics, frames


@pytest.fixture(scope="module")
def nets(random_models_dir):
    from nbx_edge.nets import Nets, read_manifest

    precision = "int8" if "int8" in read_manifest(random_models_dir)["graphs"] else "fp32"
    # one ORT thread: several tests build the same map twice and compare bit for bit, and with two
    # threads the encoder has been seen to give different latents for the same input (rarely)
    return Nets.load(random_models_dir, precision=precision, threads=1)


def _edge(nets, frames, intr, n=N_FRAMES, **kw):
    e = Edge(EdgeConfig(map_frame="enu", **kw), models=nets)
    for f in frames[:n]:
        e.integrate(f.depth_mm, f.T_world_cam, intr, stamp=f.stamp_s)
    e.flush()
    return e


@pytest.fixture(scope="module")
def edge(nets, sim):
    _, intr, frames = sim
    return _edge(nets, frames, intr)


def _probe_points(sim, n=4000, seed=0):
    scene, _, _ = sim
    lo, hi = scene.bounds_m
    return np.random.default_rng(seed).uniform(lo - 1.0, hi + 1.0, (n, 3))


def test_integrate_allocates_tri_state(edge, sim):
    s = edge.stats()
    assert s["frames"] == N_FRAMES and s["voxels_encoded"] > 0 and s["voxels_dirty"] == 0
    assert s["voxels_decoded"] == s["voxels_encoded"] and s["voxels_free"] > 0
    assert s["voxels_allocated"] == s["voxels_decoded"] + s["voxels_free"] + s["voxels_unknown"]
    prob, st = edge.occupancy(_probe_points(sim))
    assert set(np.unique(st)) <= {UNKNOWN, FREE, OCCUPIED} and (st == UNKNOWN).any() and (st == FREE).any()
    # P_occ is the net's (NaN where not decoded): a free node is one the net calls free, or one evidence
    # alone speaks for; unknown nodes in decoded voxels are those no ray reached
    free_p = prob[st == FREE]
    assert np.all((free_p < edge.tau_occ) | np.isnan(free_p)) and np.isnan(free_p).any()
    assert np.isnan(prob[st == UNKNOWN]).any() and (~np.isnan(prob[st == UNKNOWN])).any()
    assert np.any(prob[st == OCCUPIED] >= edge.tau_occ)
    far = np.array([[100.0, 100.0, 1.0], [101.0, 100.0, 1.0]])
    assert edge.occupancy(far)[1].tolist() == [UNKNOWN, UNKNOWN]
    assert not edge.is_free(far) and edge.is_free(far, unknown_is_free=True)
    # sensor positions: allocated by the rays that start there, so never unknown
    _, _, frames = sim
    cams = np.array([f.T_world_cam[:3, 3] for f in frames])
    m_state = edge.map.qstate[edge.map.slots_of(_keys_of(edge, cams))]
    assert np.all(m_state > 0) or np.all(edge.map.hit[edge.map.slots_of(_keys_of(edge, cams))][m_state == 0])


def _keys_of(edge, pts_map):
    from nbx_edge import geometry as G

    pn = G.transform_points_f64(edge.config.network_from_map, np.asarray(pts_map, float))
    return G.pack_keys(np.floor((pn - edge._origin) / edge.config.voxel_size_m).astype(np.int64))


def test_scalar_and_batch_agree(edge, sim):
    rng = np.random.default_rng(1)
    a = _probe_points(sim, 200, seed=2)
    segs = np.stack([a, a + rng.normal(size=a.shape)], 1)
    for r in (0.0, 0.3):
        for unk in (False, True):
            batch = edge.is_free_batch(segs, radius=r, unknown_is_free=unk)
            assert batch.tolist() == [edge.is_free(s, radius=r, unknown_is_free=unk) for s in segs]
    p, s = edge.occupancy(a)
    for i in range(0, 200, 17):
        pi, si = edge.occupancy(a[i:i + 1])
        assert si[0] == s[i] and (np.isnan(pi[0]) and np.isnan(p[i]) or pi[0] == p[i])


def test_is_free_refuses_bad_segments_and_radii(edge):
    ok = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    for bad in ([[0, 0, 0], [np.nan, 0, 0]], [[np.inf, 0, 0], [1, 0, 0]]):
        with pytest.raises(ValueError, match="segment must be finite"):
            edge.is_free(np.array(bad, float))
        with pytest.raises(ValueError, match="segments must be a finite"):
            edge.is_free_batch(np.array(bad, float)[None])
    with pytest.raises(ValueError, match=r"segment must be \[2,3\]"):
        edge.is_free(np.zeros((3, 3)))
    for r in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="radius must be"):
            edge.is_free(ok, radius=r)
        with pytest.raises(ValueError, match="radius must be"):
            edge.is_free_batch(ok[None], radius=r)
    assert edge.is_free(ok.tolist()) == bool(edge.is_free_batch(ok[None])[0])  # lists are accepted


def test_ray_ranges_consistent_with_occupancy(edge, sim):
    _, _, frames = sim
    o = frames[-1].T_world_cam[:3, 3]
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
    rng_, st = edge.ray_ranges(o, dirs * 3.0, max_range_m=5.0, step_m=0.05)
    assert rng_.shape == (72,) and np.all((rng_ >= 0) & (rng_ <= 5.0))
    hit = st != FREE
    _, s_at = edge.occupancy(o + dirs[hit] * rng_[hit, None])
    assert np.array_equal(s_at, st[hit])
    with pytest.raises(ValueError, match="non-zero"):
        edge.ray_ranges(o, np.zeros((1, 3)), 5.0)


def test_map_frame_conventions_agree(nets, sim, edge):
    """The same flight given in NED instead of ENU builds the same map (network frame inside)."""
    _, intr, frames = sim
    T_ned_enu = make_transform(R_ENU_NED.T)
    e = Edge(EdgeConfig(map_frame="ned"), models=nets)
    e.integrate(frames[0].depth_mm, T_ned_enu @ frames[0].T_world_cam, intr)
    e.flush()
    ref = _edge(nets, frames, intr, n=1)
    p = _probe_points(sim, 2000)
    pa, sa = ref.occupancy(p)
    pb, sb = e.occupancy(p @ T_ned_enu[:3, :3].T)
    assert np.array_equal(sa, sb)
    assert np.allclose(np.nan_to_num(pa), np.nan_to_num(pb), atol=1e-6)


def test_bad_input_is_refused_and_loses_nothing(edge, sim):
    _, intr, frames = sim
    before = edge.stats()
    f = frames[0]
    with pytest.raises(ValueError, match="depth must be"):
        edge.integrate(f.depth_mm[:-1], f.T_world_cam, intr)
    with pytest.raises(ValueError, match="uint16"):
        edge.integrate(f.depth_mm.astype(np.int32), f.T_world_cam, intr)
    with pytest.raises(ValueError, match="rigid"):
        edge.integrate(f.depth_mm, f.T_world_cam * 2, intr)
    with pytest.raises(ValueError, match="finite"):
        edge.integrate_points(np.array([[0, 0, np.nan]]), np.zeros(3))
    for bad in (None, (intr.fx, intr.fy, intr.cx, intr.cy), {"fx": 1.0}):  # TypeError naming intrinsics
        with pytest.raises(TypeError, match="intrinsics"):
            edge.integrate(f.depth_mm, f.T_world_cam, bad)
    with pytest.raises(ValueError, match="pinhole"):
        edge.integrate(f.depth_mm, f.T_world_cam, [[intr.fx, 1.0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1]])
    with pytest.raises(ValueError, match="2-D"):
        edge.integrate(f.depth_mm.ravel(), f.T_world_cam, intr.matrix)
    with pytest.raises(ValueError, match="segment"):
        edge.is_free(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="radius"):
        edge.is_free(np.zeros((2, 3)), radius=-1)
    assert edge.stats()["frames"] == before["frames"] and edge.stats()["voxels_allocated"] == before["voxels_allocated"]


def test_intrinsics_as_a_mapping_or_a_matrix_give_the_same_map(nets, sim):
    """Edge.integrate takes an Intrinsics, a mapping of its fields or a 3x3 K (the size from the frame)."""
    _, intr, frames = sim
    maps = []
    for k in (intr, intr.as_dict(), intr.matrix, intr.matrix.tolist()):
        e = Edge(EdgeConfig(map_frame="enu"), models=nets)
        e.integrate(frames[0].depth_mm, frames[0].T_world_cam, k)
        maps.append(e.map.snapshot())
    for m in maps[1:]:
        assert m.keys() == maps[0].keys() and all(np.array_equal(m[k], maps[0][k]) for k in m)


def test_unsampled_returns_are_never_free(nets):
    """A small object (4 pixels: the 5% sample of this frame holds none of them) in front of a wall:
    its voxel is crossed by rays to the wall but holds returns, so it must not be FREE."""
    from nbx_edge.intrinsics import PRIMESENSE

    depth = np.full((480, 640), 2900, np.uint16)  # wall at 2.9 m
    depth[239:241, 319:321] = 1500  # 2 x 2 pixel object at 1.5 m on the optical axis
    e = Edge(EdgeConfig(map_frame="enu"), models=nets)
    T = make_transform(np.eye(3), (0.5, 0.5, 0.5))  # camera at a voxel centre looking along +z
    e.integrate(depth, T, PRIMESENSE)
    _, st = e.occupancy(np.array([[0.5, 0.5, 2.0], [0.5, 0.5, 0.9]]))  # the object's voxel, a voxel before it
    assert st[0] != FREE and st[1] == FREE
    assert not e.is_free(np.array([[0.5, 0.5, 0.6], [0.5, 0.5, 2.5]]))


def _nearest_nodes(edge, frame, intr) -> np.ndarray:
    """numpy reference: global node indices [K,3] nearest to every valid pixel's return of a frame."""
    z = frame.depth_mm.astype(np.float64) / 1000.0
    v, u = np.nonzero((z > edge.config.depth_min_m) & (z < edge.config.depth_max_m))
    z = z[v, u]
    pc = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], 1)
    T = edge._T_net_map @ frame.T_world_cam
    pn = pc @ T[:3, :3].T + T[:3, 3]
    return np.floor((pn - edge._origin) / edge._spacing + 0.5).astype(np.int64)


def test_node_evidence_in_the_map(nets, sim):
    """With measured_nodes_occupied (default) the node nearest to every return of the last frame reads
    OCCUPIED whatever the net decodes and whether or not its voxel was encoded; only returns' nodes hold
    positive evidence; evidence never frees a node the net calls occupied. Without it the map is the
    net's alone (no evidence). The decoded logits (and so the mesh) are the same either way."""
    _, intr, frames = sim
    on = _edge(nets, frames, intr)
    off = _edge(nets, frames, intr, measured_nodes_occupied=False)
    n, m = on.map.n_dense, on.map
    assert off.map.n_dense == n and np.array_equal(off.map.logits[:n], m.logits[:n])
    assert off.map.n_ev == 0 and m.n_ev > n  # also voxels that held returns but were never encoded
    n_ax = on._n
    positive = np.argwhere(m.evidence[: m.n_ev] > 0)  # [K, 4]: evidence entry, local node
    g_pos = G.unpack_keys(m.ev_keys[positive[:, 0]]) * n_ax + positive[:, 1:]
    every = np.unique(np.concatenate([_nearest_nodes(on, f, intr) for f in frames[:N_FRAMES]]), axis=0)
    last = np.unique(_nearest_nodes(on, frames[N_FRAMES - 1], intr), axis=0)
    as_set = lambda g: {tuple(r) for r in g}  # noqa: E731
    assert len(g_pos) and as_set(g_pos) <= as_set(every) and as_set(last) <= as_set(g_pos)
    T_map_net = np.linalg.inv(on._T_net_map)
    p_map = (on._origin + last * on._spacing) @ T_map_net[:3, :3].T + T_map_net[:3, 3]
    for e in (on, off):
        e.set_tau_occ(0.99)  # the random net decodes nearly everything free
    p_on, s_on = on.occupancy(p_map)
    p_off, s_off = off.occupancy(p_map)
    assert np.all(s_on == OCCUPIED) and np.array_equal(np.nan_to_num(p_on), np.nan_to_num(p_off))
    assert np.any(s_off == FREE) and np.any(s_off == UNKNOWN)
    probe = _probe_points(sim, 4000, seed=6)
    s_a, s_b = on.occupancy(probe)[1], off.occupancy(probe)[1]
    assert not np.any((s_a == FREE) & (s_b == OCCUPIED)) and np.any(s_a != s_b)
    segs = np.stack([p_map[:200], p_map[:200] + 0.01], 1)  # short segments at measured nodes
    assert not on.is_free_batch(segs, unknown_is_free=True).any() and off.is_free_batch(segs).any()


def _points_edge(nets, **kw):
    """An Edge whose map frame is the network frame (voxel (i, j, k) spans [i, i + 1) x ... in map metres)."""
    e = Edge(EdgeConfig(T_net_map=np.eye(4).tolist(), **kw), models=nets)
    e.set_tau_occ(0.99)  # the random net decodes (nearly) everything free: what blocks is the evidence
    return e


def _wall(x0, x1, y0, y1, z, step=0.01):
    x, y = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step), indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


def test_return_below_the_update_threshold_stays_blocked(nets):
    """An object seen by one frame with too few of its points to encode its voxel, then a frame that
    encodes that voxel without seeing the object: the segment through the object stays blocked (it was
    answered free when only encoded voxels kept their returns' nodes)."""
    e = _points_edge(nets, accumulate_below_threshold=False)
    obj = np.array([[2.51, 0.51, 0.91], [2.51, 0.53, 0.91], [2.53, 0.51, 0.91]])  # voxel (2,0,0), near its top
    wall = _wall(-1.0, 1.0, -1.0, 1.0, 0.5)                              # voxels (-1..0, -1..0, 0)
    e.integrate_points(np.concatenate([wall, obj]), np.array([0.0, 0.0, 3.0]))
    key = G.pack_keys(np.array([[2, 0, 0]]))
    slot = e.map.slots_of(key)[0]
    assert slot >= 0 and e.map.dense[slot] < 0  # it held returns, below the 5% threshold: not encoded
    floor = _wall(2.05, 2.95, 0.05, 0.95, 0.05)                          # the same voxel's bottom
    e.integrate_points(floor, np.array([2.5, 0.5, -0.9]))                # from below: no ray reaches the object
    assert e.map.qstate[e.map.slots_of(key)[0]] == 2                     # encoded and decoded now
    through = np.array([[2.3, 0.51, 0.91], [2.7, 0.51, 0.91]])
    assert not e.is_free(through, unknown_is_free=True) and not e.is_free(through)
    assert e.occupancy(obj)[1].tolist() == [OCCUPIED] * 3


def test_rays_clear_a_stray_return_and_unseen_stays_unknown(nets):
    """A return that later frames' rays clearly pass through (2 frames with hit_logodds 2) stops
    blocking; the nodes behind a wall no ray reached stay unknown although the net decodes them."""
    e = _points_edge(nets)
    sensor = np.array([0.5, 0.5, 3.8])
    wall = _wall(0.05, 0.95, 0.05, 0.95, 0.3)
    stray = np.array([[0.5, 0.5, 1.5]])
    e.integrate_points(np.concatenate([wall, stray]), sensor)
    _, st = e.occupancy(stray)
    assert st[0] == OCCUPIED
    for k in range(2):
        e.integrate_points(wall + [0.0, 0.0, 0.001 * k], sensor)
        _, st = e.occupancy(stray)
        assert st[0] == (OCCUPIED if k == 0 else FREE)
    _, st = e.occupancy(np.array([[0.5, 0.5, 0.3], [0.5, 0.5, 0.1], [0.5, 0.5, 0.5]]))
    assert st.tolist() == [OCCUPIED, UNKNOWN, FREE]  # the wall, behind it, in front of it


def test_depth_frames_clear_what_moved_and_keep_the_unseen_unknown(nets):
    """Depth frames give misses by projection (every pixel): an object seen in one frame and gone in the
    next two (hit_logodds 2) reads free again; the wall stays occupied, the space behind it unknown."""
    from nbx_edge.intrinsics import PRIMESENSE

    e = _points_edge(nets)
    T = make_transform(np.eye(3), (0.5, 0.5, 0.0))  # camera optical = map = network axes, looking along +z
    wall = np.full((480, 640), 2500, np.uint16)
    with_object = wall.copy()
    with_object[200:280, 280:360] = 1500              # a 0.23 m object at 1.5 m
    obj = np.array([[0.5, 0.5, 1.5]])
    for k, depth in enumerate((with_object, wall, wall)):
        e.integrate(depth, T, PRIMESENSE)
        assert e.occupancy(obj)[1][0] == (OCCUPIED if k < 2 else FREE), k
    _, st = e.occupancy(np.array([[0.5, 0.5, 2.5], [0.5, 0.5, 2.8], [0.5, 0.5, 1.0]]))
    assert st.tolist() == [OCCUPIED, UNKNOWN, FREE]  # the wall, behind it, in front of it


def test_pending_points_encode_a_voxel_no_frame_could(nets):
    """A voxel that receives a few points in each of many frames (below the per-frame threshold every
    time) is encoded once the points it gathered pass the threshold; without accumulation it never is."""
    key = G.pack_keys(np.array([[2, 0, 0]]))
    encoded = {}
    for acc in (True, False):
        e = _points_edge(nets, accumulate_below_threshold=acc)
        rng = np.random.default_rng(0)
        for k in range(12):
            wall = _wall(-1.0, 1.0, -1.0, 1.0, 0.5, step=0.02)            # 10,000 points
            few = rng.uniform([2.1, 0.1, 0.1], [2.9, 0.9, 0.2], (60, 3))   # 60 < 5% of them, every frame
            e.integrate_points(np.concatenate([wall, few]), np.array([0.0, 0.0, 3.0]))
        s = e.map.slots_of(key)[0]
        encoded[acc] = bool(s >= 0 and e.map.dense[s] >= 0 and e.map.qstate[s] == 2)
    assert encoded == {True: True, False: False}


def test_latent_cell_weights_in_the_map(nets, sim):
    """latent_unobserved_weight 1.0 keeps the paper's plain mean bit for bit (weight_sum = count); below 1
    every cell's weight sum lies between w N_v and N_v, the cells no frame had points in sit at w N_v, and
    the latents are the weighted means of the same per-frame codes."""
    _, intr, frames = sim
    plain = _edge(nets, frames, intr, latent_unobserved_weight=1.0)
    weighted = _edge(nets, frames, intr, latent_unobserved_weight=0.3)
    n, p, w = plain.map.n_dense, plain.map, weighted.map
    assert w.n_dense == n and np.array_equal(w.count[:n], p.count[:n]) and p.count[:n].max() > 1
    cnt = p.count[:n, None, None, None].astype(np.float32)
    assert np.array_equal(p.weight_sum[:n], np.broadcast_to(cnt, p.weight_sum[:n].shape))
    assert np.array_equal(p.latent_mean(np.arange(n)), p.latent_sum[:n] / cnt[:, None])
    ws = w.weight_sum[:n]
    assert np.all(ws >= np.float32(0.3) * cnt - 1e-5) and np.all(ws <= cnt + 1e-5)
    assert np.any(np.isclose(ws, 0.3 * cnt)) and np.any(ws == cnt)  # unseen cells, cells seen every time
    assert np.any((ws > 0.3 * cnt + 1e-3) & (ws < cnt - 1e-3))  # seen by some of the updating frames only
    seen = np.isclose(ws, cnt)  # cells every update saw: the same codes, the same mean
    mp, mw = p.latent_mean(np.arange(n)), w.latent_mean(np.arange(n))
    assert np.allclose(np.moveaxis(mw, 1, -1)[seen], np.moveaxis(mp, 1, -1)[seen], atol=1e-5)
    assert not np.allclose(mw, mp, atol=1e-3)


def test_empty_frame(nets, sim):
    _, intr, frames = sim
    e = Edge(EdgeConfig(map_frame="enu"), models=nets)
    r = e.integrate(np.zeros_like(frames[0].depth_mm), frames[0].T_world_cam, intr)
    assert r == {"points": 0, "voxels_encoded": 0, "voxels_decoded": 0, "voxels_observed": 0}
    assert e.stats()["voxels_allocated"] == 0 and not e.is_free(np.zeros((2, 3)))


def test_save_load_round_trip_and_corrupt_file(edge, nets, sim, tmp_path):
    _, intr, frames = sim
    p = tmp_path / "map.nbxmap"
    edge.save(p)
    e2 = Edge.load(p, models=nets)
    pts = _probe_points(sim, 3000, seed=4)
    a, b = edge.occupancy(pts), e2.occupancy(pts)
    assert np.array_equal(a[1], b[1]) and np.array_equal(np.nan_to_num(a[0]), np.nan_to_num(b[0]))
    segs = np.stack([pts[:300], pts[300:600]], 1)
    assert np.array_equal(edge.is_free_batch(segs, 0.3), e2.is_free_batch(segs, 0.3))
    s1, s2 = edge.stats(), e2.stats()
    for k in ("frames", "voxels_allocated", "voxels_encoded", "voxels_free", "voxels_decoded", "voxels_unknown"):
        assert s1[k] == s2[k], k
    n, m2 = edge.map.n_dense, e2.map
    for name in ("evidence", "ev", "ev_keys", "block_max", "voxel_max"):
        assert np.array_equal(getattr(m2, name)[: m2.n_ev if name in ("evidence", "ev_keys") else m2.n_slots],
                              getattr(edge.map, name)[: edge.map.n_ev if name in ("evidence", "ev_keys")
                                                      else edge.map.n_slots]), name
    # a map saved before node evidence (node_hit per encoded voxel, or nothing) keeps its old meaning: its
    # measured nodes are hits, decoded voxels are the net's elsewhere, voxels never decoded stay unknown
    from nbx_edge import mapfile

    meta, arrays = mapfile.load(p)
    old = {k: v for k, v in arrays.items() if k not in ("evidence", "ev", "ev_keys")}
    node_hit = np.zeros(arrays["logits"].shape, np.bool_)
    node_hit[0, 3, 4, 5] = True
    mapfile.save(tmp_path / "old.nbxmap", meta, {**old, "node_hit": node_hit})
    e3 = Edge.load(tmp_path / "old.nbxmap", models=nets)
    assert e3.map.n_ev == n and np.count_nonzero(e3.map.evidence[:n] > 0) == 1
    assert np.count_nonzero(e3.map.evidence[:n] == 0) == (e3.map.qstate[e3.map.slots_of(e3.map.dense_keys[:n])]
                                                          == 2).sum() * edge._n ** 3 - 1
    mapfile.save(tmp_path / "bad.nbxmap", meta, {**old, "node_hit": node_hit[:, :3].copy()})
    with pytest.raises(MapFileError, match="node_hit"):
        Edge.load(tmp_path / "bad.nbxmap", models=nets)
    mapfile.save(tmp_path / "bad_ev.nbxmap", meta, {**arrays, "evidence": arrays["evidence"][:, :3].copy()})
    with pytest.raises(MapFileError, match="evidence"):
        Edge.load(tmp_path / "bad_ev.nbxmap", models=nets)
    assert np.array_equal(e2.map.weight_sum[:n], edge.map.weight_sum[:n])
    # a map saved before cell weights (no weight_sum) was a plain mean: it loads with weight_sum = count
    plain = {k: v for k, v in arrays.items() if k != "weight_sum"}
    mapfile.save(tmp_path / "plain.nbxmap", meta, plain)
    ws = Edge.load(tmp_path / "plain.nbxmap", models=nets).map.weight_sum[:n]
    assert np.array_equal(ws, np.broadcast_to(edge.map.count[:n, None, None, None].astype(np.float32), ws.shape))
    mapfile.save(tmp_path / "bad_w.nbxmap", meta, {**plain, "weight_sum": np.zeros_like(arrays["weight_sum"])})
    with pytest.raises(MapFileError, match="weight_sum"):
        Edge.load(tmp_path / "bad_w.nbxmap", models=nets)
    # a loaded map keeps integrating exactly like the original (same sampling stream)
    e1 = _edge(nets, frames, intr, n=1)
    e1.save(p)
    e3 = Edge.load(p, models=nets)
    for e in (e1, e3):
        e.integrate(frames[1].depth_mm, frames[1].T_world_cam, intr)
        e.flush()
    n = e1.map.n_dense
    assert e3.map.n_dense == n
    assert np.array_equal(e1.map.latent_sum[:n], e3.map.latent_sum[:n])
    assert np.array_equal(e1.map.logits[:n], e3.map.logits[:n])
    # corrupt file: refused, left as it was
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(MapFileError, match="checksum"):
        Edge.load(p, models=nets)
    assert p.read_bytes() == bytes(raw)


def test_set_tau_occ_equals_a_map_built_at_that_threshold(edge, nets, sim, tmp_path):
    """Changing tau_occ on a live map gives the states, is_free answers and mesh of a map that was
    built with that tau_occ from the start (the logits do not depend on it)."""
    _, intr, frames = sim
    pts = _probe_points(sim, 3000, seed=5)
    p, st = edge.occupancy(pts)
    tau = float(np.median(p[(st != UNKNOWN) & (p > 0)]))  # splits the decoded nodes, unlike the default
    ref = _edge(nets, frames, intr, tau_occ=tau)
    rng = np.random.default_rng(3)
    segs = np.stack([pts[:300], pts[:300] + rng.normal(size=(300, 3))], 1)
    old = edge.tau_occ
    try:
        edge.set_tau_occ(tau)
        assert edge.tau_occ == tau == ref.tau_occ
        assert np.array_equal(edge.occupancy(pts)[1], ref.occupancy(pts)[1])
        assert not np.array_equal(edge.occupancy(pts)[1], st)
        for r in (0.0, 0.3):
            assert np.array_equal(edge.is_free_batch(segs, r), ref.is_free_batch(segs, r))
        edge.export_mesh(tmp_path / "a.ply")
        ref.export_mesh(tmp_path / "b.ply")
        assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
        edge.save(tmp_path / "m.nbx")  # the threshold travels with the map
        assert Edge.load(tmp_path / "m.nbx", models=nets).tau_occ == tau
        from nbx_edge import mapfile

        meta, arrays = mapfile.load(tmp_path / "m.nbx")
        for bad in (1.5, None):
            mapfile.save(tmp_path / "bad.nbx", {**meta, "tau_occ": bad}, arrays)
            with pytest.raises(MapFileError, match="bad tau_occ"):
                Edge.load(tmp_path / "bad.nbx", models=nets)
        with pytest.raises(AttributeError):
            edge.tau_occ = 0.5  # read-only: set_tau_occ keeps the quantized threshold in step
        for bad in (0.0, 1.0, float("nan"), -0.2):
            with pytest.raises(ValueError, match="tau_occ"):
                edge.set_tau_occ(bad)
        assert edge.tau_occ == tau
    finally:
        edge.set_tau_occ(old)
    assert np.array_equal(edge.occupancy(pts)[1], st)


def test_export_mesh(edge, tmp_path):
    from nbx_edge.sim.ply import read_ply

    info = edge.export_mesh(tmp_path / "m.ply")
    v, f = read_ply(tmp_path / "m.ply")
    assert info == {"vertices": len(v), "faces": len(f)} and len(f) > 0
    # vertices lie within the decoded voxels' box (+ one node), in the map frame
    from nbx_edge import geometry as G

    ijk = G.unpack_keys(edge.map.dense_keys[: edge.map.n_dense])
    vn = v @ edge.config.network_from_map[:3, :3].T + edge.config.network_from_map[:3, 3]
    lo = edge._origin + ijk.min(0) * 1.0 - 0.05
    hi = edge._origin + (ijk.max(0) + 1) * 1.0 + 0.05
    assert np.all((vn >= lo) & (vn <= hi))


def test_other_paper_settings(nets, sim):
    """0.5 m voxels with 0.7 m input volumes, 16^3 queries and boundary interpolation, no retraining."""
    _, intr, frames = sim
    e = _edge(nets, frames, intr, n=1, voxel_size_m=0.5, input_size_m=0.7, queries_per_axis=16,
              boundary_interpolation=True)
    s = e.stats()
    assert s["voxels_decoded"] > 0 and e.map.logits.shape[1:] == (16, 16, 16)
    # decode_points at grid nodes reproduces the stored grid (arbitrary query density)
    from nbx_edge import geometry as G

    from nbx_edge.nets import grid_queries

    d = 0
    qlo, _, _, _ = G.voxel_bounds(G.unpack_keys(e.map.dense_keys[d:d + 1]), e._origin, 0.5, 0.7)
    k = np.array([[2, 2, 2], [3, 7, 14], [13, 13, 13], [8, 2, 11]])  # interior nodes (outside the bands)
    p_net = grid_queries(qlo, 0.5, 16)[0][tuple(k.T)].astype(np.float64)  # the decoder's exact nodes
    p_map = p_net @ e.config.map_from_network[:3, :3].T  # ENU <-> network is an exact permutation
    lg = e.decode_points(p_map)
    stored = e.map.logits[d][tuple(k.T)] / 1024.0
    assert np.all(stored >= lg - 1e-6) and np.allclose(lg, stored, atol=1e-3)
    assert np.isnan(e.decode_points(np.array([[500.0, 0, 0]])))[0]
    # band nodes are blends: they lie between the own raw value and the neighbours' (probabilities)
    assert e.map.band_nodes == 1 and e.map.raw_ext.shape[1:] == (19, 19, 19)
    assert np.array_equal(e.map.logits[:, 2:14, 2:14, 2:14], e.map.raw_ext[:, 3:15, 3:15, 3:15])


def test_decode_budget_and_flush(nets, sim):
    _, intr, frames = sim
    e = Edge(EdgeConfig(map_frame="enu", decode_max_voxels_per_frame=1), models=nets)
    r = e.integrate(frames[0].depth_mm, frames[0].T_world_cam, intr)
    assert r["voxels_decoded"] == 1 and e.stats()["voxels_dirty"] == r["voxels_encoded"] - 1
    # encoded but not yet decoded voxels are unknown, never free
    unk = e.stats()["voxels_unknown"]
    assert unk >= r["voxels_encoded"] - 1
    assert e.flush() == r["voxels_encoded"] - 1 and e.stats()["voxels_dirty"] == 0


class GatedNets:
    """The real nets, with encode/decode_grid held at a gate (to prove queries don't wait)."""

    def __init__(self, nets):
        self.nets = nets
        self.tau_occ = nets.tau_occ
        self.entered = threading.Event()
        self.release = threading.Event()

    def encode(self, *a, **k):
        self.entered.set()
        assert self.release.wait(30)
        return self.nets.encode(*a, **k)

    def __getattr__(self, name):
        return getattr(self.nets, name)


def test_queries_never_wait_for_a_frame(edge, sim):
    _, intr, frames = sim
    gated = GatedNets(edge.nets)
    e = Edge(EdgeConfig(map_frame="enu"), models=gated)
    gated.release.set()
    e.integrate(frames[0].depth_mm, frames[0].T_world_cam, intr)
    gated.release.clear()
    gated.entered.clear()
    pts = _probe_points(sim, 500)
    before = e.occupancy(pts)
    t = threading.Thread(target=e.integrate, args=(frames[1].depth_mm, frames[1].T_world_cam, intr))
    t.start()
    assert gated.entered.wait(30)  # the writer is inside encode now, and blocked there
    during = e.occupancy(pts)  # must return while the frame is in flight
    free = e.is_free(np.array([pts[0], pts[1]]), radius=0.3)
    assert np.array_equal(before[1], during[1]) and isinstance(free, bool)
    gated.release.set()
    t.join(30)
    assert not t.is_alive() and e.stats()["frames"] == 2


def test_no_torn_state_under_concurrent_queries(nets, sim):
    """Every answer during integration equals the map after some whole number of frames."""
    _, intr, frames = sim
    pts = _probe_points(sim, 3000, seed=9)
    cfg = dict(map_frame="enu")
    ref = Edge(EdgeConfig(**cfg), models=nets)
    states = [ref.occupancy(pts)[1].tobytes()]
    for f in frames[:2]:
        ref.integrate(f.depth_mm, f.T_world_cam, intr)
        states.append(ref.occupancy(pts)[1].tobytes())
    e = Edge(EdgeConfig(**cfg), models=nets)
    seen, errors = [[], []], []
    done = threading.Event()

    def reader(out):
        try:
            while not done.is_set():
                out.append(e.occupancy(pts)[1].tobytes())
                e.is_free_batch(np.stack([pts[:50], pts[50:100]], 1), radius=0.3)
        except Exception as ex:  # pragma: no cover - reported below
            errors.append(ex)

    threads = [threading.Thread(target=reader, args=(out,)) for out in seen]
    for t in threads:
        t.start()
    for f in frames[:2]:
        e.integrate(f.depth_mm, f.T_world_cam, intr)
        time.sleep(0.05)
    done.set()
    for t in threads:
        t.join(10)
    assert not errors
    for out in seen:
        idx = [states.index(s) if s in states else -1 for s in out]
        assert len(idx) >= 2 and min(idx) >= 0  # no answer mixes two frames
        assert idx == sorted(idx)  # and the map only moves forward
    assert e.occupancy(pts)[1].tobytes() == states[-1]


def test_bench_json(sim, random_models_dir, tmp_path, capsys):
    import os

    import onnxruntime

    from nbx_edge import bench
    from nbx_edge.bench import run_bench
    from nbx_edge.dataset import write_redwood_folder

    _, intr, frames = sim
    write_redwood_folder(tmp_path / "seq", frames[:2], intrinsics=intr)
    out = run_bench(data=str(tmp_path / "seq"), frames=2, models=random_models_dir, precision="fp32",
                    json_only=True, baseline_frames=1)
    import json

    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(out))
    for k in ("frames", "voxels_encoded_per_frame", "encode_fps", "decode_voxels_per_s", "overall_fps",
              "is_free_us_p50", "is_free_us_p99", "bytes_per_voxel", "peak_rss_mb", "loadavg_start",
              "stage_ms_per_frame"):
        assert out[k] is not None, k
    assert out["frames"] == 2 and out["scalar_equals_batch"] and out["voxels_encoded_per_frame"] > 0
    ev = out["evidence_cost_same_run"]                  # the node evidence's memory and time per frame
    assert ev["frames"] == 1 and ev["evidence_stage_ms_per_frame"] > 0 and ev["frame_ms_mean_without"] > 0
    # per node int8 log-odds and the writer's uint8 scratch; per voxel its int64 key and uint8 flag
    assert out["bytes_per_entry"]["evidence"] == 2 * 25 ** 3 + 9 and out["voxels"]["voxels_with_evidence"] > 0
    assert out["is_free_true_segments"] > 0 and out["is_free_true_us_p99"] >= out["is_free_true_us_p50"] > 0
    m = out["machine"]                                  # figures of different CPUs are not comparable
    assert m["cpu"] and out["cpu_count"] == os.cpu_count() and set(m["isa"]) <= set(bench.ISA_FLAGS)
    assert m["onnxruntime"] == onnxruntime.__version__
    assert "machine" in out["reference_pytorch"]
