"""The paper's pose noise: zero-mean Gaussian translation noise on the two horizontal axes.

Poses T_world_cam [N,4,4] live in a gravity-aligned world frame with a known up axis (Redwood:
the network frame after the alignment matrix A, y up, so x and z are perturbed; simulator: ENU,
z up, so x and y are perturbed). The standard-normal draws depend only on the seed and the frame
count, not on sigma, so every method sees identical noisy poses and the noise of one sigma is a
scaled copy of another's (common random numbers across the sigma sweep). Optional yaw noise rotates
each camera about the world up axis through its own centre (the paper's supplementary experiment).
"""

from __future__ import annotations

import numpy as np


def horizontal_axes(up_axis: int) -> tuple[int, int]:
    """The two world axes orthogonal to up_axis (0, 1 or 2)."""
    if up_axis not in (0, 1, 2):
        raise ValueError(f"up_axis must be 0, 1 or 2, got {up_axis!r}")
    return tuple(a for a in (0, 1, 2) if a != up_axis)


def _axis_rotation(axis: int, angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    i, j = horizontal_axes(axis)
    if axis == 1:  # right-handed order about y is (z, x)
        i, j = j, i
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def perturb_poses(T_world_cam: np.ndarray, sigma_t_m: float, up_axis: int, seed: int,
                  sigma_yaw_deg: float = 0.0, all_axes: bool = False) -> np.ndarray:
    """Noisy copies [N,4,4] of camera poses [N,4,4].

    Adds N(0, sigma_t_m^2) to the two horizontal translation components (all three with
    all_axes=True) and, with sigma_yaw_deg > 0, rotates each camera by N(0, sigma_yaw_deg^2)
    about the world up axis through the camera centre. Same seed -> same draws.
    """
    T = np.array(T_world_cam, dtype=np.float64, copy=True)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam must be [N,4,4], got {T.shape}")
    if sigma_t_m < 0 or sigma_yaw_deg < 0:
        raise ValueError(f"noise sigmas must be >= 0, got sigma_t_m={sigma_t_m}, sigma_yaw_deg={sigma_yaw_deg}")
    axes = [0, 1, 2] if all_axes else list(horizontal_axes(up_axis))
    rng_t = np.random.default_rng([seed, 0])
    z_t = rng_t.standard_normal((len(T), 3))  # always 3 columns: horizontal draws match all_axes'
    T[:, axes, 3] += sigma_t_m * z_t[:, axes]
    if sigma_yaw_deg > 0:
        yaw = np.radians(sigma_yaw_deg) * np.random.default_rng([seed, 1]).standard_normal(len(T))
        for k in range(len(T)):
            T[k, :3, :3] = _axis_rotation(up_axis, yaw[k]) @ T[k, :3, :3]
    return T
