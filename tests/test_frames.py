"""frames.rigid_transform: real pose files' small rotation errors are accepted and re-orthonormalised,
clearly non-rigid matrices are refused with the size of the error; every reader of poses uses it."""
import numpy as np
import pytest

from nbx_edge.config import ConfigError, EdgeConfig
from nbx_edge.dataset import read_pose
from nbx_edge.frames import rigid_transform


def _rotation(seed=0):
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.diag(r)) * np.sign(np.linalg.det(q * np.sign(np.diag(r))))


def _pose(err, seed=0):
    T = np.eye(4)
    T[:3, :3] = _rotation(seed) + err * np.random.default_rng(seed + 1).uniform(-1, 1, (3, 3))
    T[:3, 3] = [1.0, -2.0, 0.5]
    return T


def test_small_errors_are_re_orthonormalised():
    T = _pose(2e-4)  # |R R^T - I| about 4e-4, as in real datasets' text files
    assert np.abs(T[:3, :3] @ T[:3, :3].T - np.eye(3)).max() > 1e-4
    out = rigid_transform(T)
    R = out[:3, :3]
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12 and np.linalg.det(R) == pytest.approx(1.0)
    assert np.array_equal(out[:3, 3], T[:3, 3]) and np.abs(R - T[:3, :3]).max() < 1e-3


@pytest.mark.parametrize("bad, match", [
    (_pose(0.05), r"off orthonormal by 0\.\d"), (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant -1"),
    (np.vstack([_pose(0)[:3], [[0, 0, 1, 1]]]), "last row"), (np.full((4, 4), np.nan), "finite"),
    (np.eye(3), "4x4")])
def test_non_rigid_is_refused_with_the_error(bad, match):
    with pytest.raises(ValueError, match=match):
        rigid_transform(bad, "T_test")
    with pytest.raises(ValueError, match="T_test"):
        rigid_transform(bad, "T_test")


def test_pose_files_and_config_use_it(tmp_path):
    T = _pose(2e-4, seed=3)
    p = tmp_path / "frame-000000.pose.txt"
    np.savetxt(p, T, fmt="%.6f")
    R = read_pose(p)[:3, :3]
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12
    np.savetxt(p, _pose(0.05), fmt="%.6f")
    with pytest.raises(ValueError, match="frame-000000.pose.txt.*off orthonormal"):
        read_pose(p)
    assert np.abs(np.asarray(EdgeConfig(T_net_map=T).T_net_map)[:3, :3] - rigid_transform(T)[:3, :3]).max() == 0
    with pytest.raises(ConfigError, match="T_net_map"):
        EdgeConfig(T_net_map=_pose(0.05))
