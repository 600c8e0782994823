"""Coordinate frames and rigid transforms, in one place.

Frames used across nbx-edge:

- map frame, NED (default): x north, y east, z down, metres; what MAVLink LOCAL_* gives.
- map frame, ENU: x east, y north, z up.
- body FRD: x forward, y right, z down (MAVLink body frame); body FLU (ROS) pairs with ENU.
- camera optical: x right, y down, z forward (pinhole convention, depth along +z).
- network frame: y up (ShapeNet convention the NeuralBlox nets were trained on), gravity along -y.
  From ENU: (x_net, y_net, z_net) = (east, up, -north).

All transforms are 4x4 float64 homogeneous matrices named ``T_to_from`` (``T_map_cam`` maps
camera points into the map frame). Quaternions are (w, x, y, z), Hamilton, active rotation.
"""

from __future__ import annotations

import numpy as np

MAP_FRAMES = ("ned", "enu")

# Rotation parts, 3x3.
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_NET_ENU = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# Body FLU (ROS, used with ENU) <-> body FRD (MAVLink, used with NED); self-inverse.
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
# Body FRD -> camera optical for a forward-looking camera (camera z = body x, camera x = body y,
# camera y = body z); R_BODY_CAM maps optical vectors into FRD.
R_BODY_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def make_transform(rotation: np.ndarray, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a translation [3]."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def network_from_map(map_frame: str = "ned") -> np.ndarray:
    """T_net_map [4,4]: the fixed axis permutation from a map frame to the y-up network frame."""
    if map_frame == "enu":
        return make_transform(R_NET_ENU)
    if map_frame == "ned":
        return make_transform(R_NET_ENU @ R_ENU_NED)
    raise ValueError(f"map_frame must be one of {MAP_FRAMES}, got {map_frame!r}")


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points [N,3]; returns [N,3] in the points' dtype."""
    points = np.asarray(points)
    out = points @ T[:3, :3].T.astype(points.dtype) + T[:3, 3].astype(points.dtype)
    return out.astype(points.dtype, copy=False)


RIGID_TOL = 5e-3  # largest |R R^T - I| entry a rigid transform may have (real pose files: up to 4e-4 seen)


def rigid_transform(T, name: str = "transform", tol: float = RIGID_TOL) -> np.ndarray:
    """T as a float64 [4,4] rigid transform: finite, last row 0 0 0 1, a rotation part within tol of
    orthonormal with det +1, which is replaced by the nearest rotation (SVD; rounding in text files and
    float32 sources) unless it is orthonormal to 1e-12 already. ValueError naming `name` and the size of the error otherwise."""
    T = np.array(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError(f"{name} must be a rigid transform: its last row is {T[3].tolist()}, not 0 0 0 1")
    R = T[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > tol or np.linalg.det(R) <= 0:
        raise ValueError(f"{name} must be a rigid transform: its rotation is off orthonormal by {err:.2g} "
                         f"(at most {tol:g} is accepted) and has determinant {np.linalg.det(R):.3g}")
    if err > 1e-12:  # orthonormal to rounding: kept bit for bit (files round-trip exactly)
        U, _, Vt = np.linalg.svd(R)
        T[:3, :3] = U @ Vt
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R = T[:3, :3]
    return make_transform(R.T, -R.T @ T[:3, 3])


def quat_to_rotation(q) -> np.ndarray:
    """Rotation matrix [3,3] from a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 from a rotation matrix [3,3]."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_slerp(q0, q1, t: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (w, x, y, z), t in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(d)
    s = np.sin(theta)
    return (np.sin((1 - t) * theta) * q0 + np.sin(t * theta) * q1) / s
