"""PendingPoints: per-voxel points of frames below the update threshold, bounded, aged, taken once."""
import numpy as np

from nbx_edge.pending import PendingPoints


def test_points_gather_until_they_pass_the_threshold():
    p = PendingPoints(max_points=5, max_age_frames=2)
    keys = np.array([10, 20])
    pts = np.arange(18, dtype=np.float32).reshape(6, 3)
    p.add(keys, pts, np.array([0, 1, 0, 1, 0, 0]), frame=0)
    assert len(p) == 2 and p.n_points() == 6
    k, x, c = p.take_ready(3.5, frame=0)  # voxel 10 holds 4 points > 3.5, voxel 20 holds 2
    assert k.tolist() == [10] and np.array_equal(x, pts[[0, 2, 4, 5]]) and c.tolist() == [0] * 4
    assert len(p) == 1 and p.n_points() == 2
    p.add(np.array([20]), np.ones((6, 3), np.float32), np.zeros(6, np.int64), frame=1)
    assert p.n_points() == 5  # at most max_points, the newest
    k, x, _ = p.take_ready(4, frame=1)
    assert k.tolist() == [20] and np.array_equal(x, np.ones((5, 3), np.float32)) and p.n_points() == 0


def test_old_entries_are_dropped_and_discard_forgets():
    p = PendingPoints(max_points=100, max_age_frames=2)
    p.add(np.array([1, 2]), np.zeros((2, 3), np.float32), np.array([0, 1]), frame=0)
    p.add(np.array([2]), np.zeros((1, 3), np.float32), np.array([0]), frame=2)
    assert p.take_ready(10, frame=3)[0].size == 0 and len(p) == 1 and p.n_points() == 2  # voxel 1 aged out
    p.discard(np.array([2, 3]))
    assert len(p) == 0 and p.n_points() == 0
