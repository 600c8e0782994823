"""TSDF baseline (Open3D) and the tri-state voxel queries on a tiny synthetic scene."""

import numpy as np
import pytest

from nbx_edge.eval.tsdf import TsdfConfig, TsdfMap
from nbx_edge.eval.voxel_queries import FREE, OCCUPIED, UNKNOWN, VoxelStateGrid, segment_samples
from nbx_edge.frames import make_transform
from nbx_edge.intrinsics import Intrinsics

K = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)  # half-width of the view at depth z: 0.63 z


def wall_map(carve=True, voxel=0.04):
    """A wall z = 2 m seen by cameras at the origin and 0.2 m to its side (looking along +z)."""
    m = TsdfMap(TsdfConfig(voxel_size_m=voxel, carve_free_space=carve, carve_pixel_stride=2))
    depth = np.full((K.height, K.width), 2000, np.uint16)
    for x in (0.0, 0.2):
        m.integrate(depth, make_transform(np.eye(3), (x, 0.0, 0.0)), K)
    return m


def test_mesh_lies_on_the_wall():
    V, F = wall_map().mesh()
    assert len(F) > 100
    assert np.abs(V[:, 2] - 2.0).max() < 0.01
    assert np.abs(V[:, 0]).max() < 1.6 and np.abs(V[:, 1]).max() < 1.2  # inside the views


def test_tri_state_occupancy_and_carving():
    m = wall_map()
    pts = np.array([[0, 0, 1.0], [0, 0, 2.0], [0, 0, 3.0], [5.0, 0, 1.0]])
    assert list(m.occupancy(pts)) == [FREE, OCCUPIED, UNKNOWN, UNKNOWN]
    # without carving only the truncation band is allocated: the space in front stays unknown
    assert wall_map(carve=False).occupancy(pts[:1])[0] == UNKNOWN


def test_is_free_batch_semantics():
    m = wall_map()
    segs = np.array([[[0, 0, 0.5], [0, 0, 1.5]],      # in front of the wall
                     [[0, 0, 1.0], [0, 0, 2.5]],      # through the wall
                     [[0, 0, 1.0], [3.0, 0, 1.0]]])   # leaves the views: unknown
    assert list(m.is_free_batch(segs, 0.0)) == [True, False, False]
    assert list(m.is_free_batch(segs, 0.0, unknown_is_free=True)) == [True, False, True]
    mid = np.array([[[0, 0, 1.0], [0, 0, 1.5]]])
    assert m.is_free_batch(mid, 0.2)[0]          # the capsule stays in the observed free space
    assert not m.is_free_batch(mid, 0.6)[0]      # the 0.6 m capsule reaches the wall at 2 m


def test_bad_depth_is_rejected():
    m = TsdfMap()
    with pytest.raises(ValueError, match="uint16"):
        m.integrate(np.zeros((K.height, K.width), np.float32), np.eye(4), K)
    with pytest.raises(ValueError, match="voxel_size_m"):
        TsdfConfig(voxel_size_m=0.0)


def test_voxel_grid_capsule_clearance():
    vs = 0.05
    states = np.full((41, 41, 41), FREE, np.uint8)
    states[20, 20, 20] = OCCUPIED                 # one obstacle voxel at (1, 1, 1) m
    g = VoxelStateGrid(states, np.zeros(3, np.int64), vs)
    for d, r, free in [(0.3, 0.2, True), (0.3, 0.35, False), (0.0, 0.0, False), (0.12, 0.0, True)]:
        seg = np.array([[[0.2, 1.0 + d, 1.0], [1.8, 1.0 + d, 1.0]]])
        assert g.is_free_batch(seg, r)[0] == free, (d, r)
    # outside the grid is unknown: blocked unless unknown_is_free
    out = np.array([[[1.0, 1.0, 1.5], [1.0, 1.0, 4.0]]])
    assert not g.is_free_batch(out, 0.0)[0] and g.is_free_batch(out, 0.0, unknown_is_free=True)[0]
    assert g.state_at(np.array([[1.0, 1.0, 1.0], [9.0, 9.0, 9.0]])).tolist() == [OCCUPIED, UNKNOWN]


def test_segment_samples_spacing_and_ends():
    segs = np.array([[[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [0, 0, 0]]], float)
    p, starts = segment_samples(segs, 0.1)
    assert starts.tolist() == [0, 11] and len(p) == 12
    assert np.allclose(p[0], 0) and np.allclose(p[10], [1, 0, 0]) and np.diff(p[:11, 0]).max() <= 0.1 + 1e-12
