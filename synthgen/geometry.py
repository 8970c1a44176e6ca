"""Rigid-body geometry in the OpenCV camera convention (DESIGN.md, "Conventions").

x_cam = R x_model + t; pixel (u, v) is the integer coordinate of a pixel centre;
quaternions are (w, x, y, z), unit, w >= 0. Lengths in metres.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "check_intrinsics",
    "project_points",
    "quaternion_to_rotation_matrix",
    "random_rotations",
    "rotation_matrix_to_quaternion",
    "transform_points",
]


def random_rotations(rng: np.random.Generator, count: int | None = None) -> np.ndarray:
    """Rotations uniform on SO(3) (Haar measure), from uniform unit quaternions.

    A normalised 4D Gaussian is uniform on S^3, and S^3 -> SO(3) preserves uniformity.

    Returns:
        (3, 3) float64 when `count` is None, else (count, 3, 3).
    """
    q = rng.standard_normal((1 if count is None else count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quaternion_to_rotation_matrix(q)
    return R[0] if count is None else R


def quaternion_to_rotation_matrix(q: np.ndarray) -> np.ndarray:
    """(*, 4) quaternions (w, x, y, z) -> (*, 3, 3) rotation matrices; q is normalised first."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must have shape (*, 4), got {q.shape}")
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )  # fmt: skip
    return R.reshape(q.shape[:-1] + (3, 3))


def rotation_matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(*, 3, 3) rotation matrices -> (*, 4) unit quaternions (w, x, y, z) with w >= 0."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (*, 3, 3), got {R.shape}")
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    q[q[:, 0] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 3) model points -> (n, 3) camera points, x_cam = R x + t (metres)."""
    return np.asarray(points, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T + np.asarray(t).reshape(1, 3)


def project_points(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(n, 3) camera points (z > 0) -> (n, 2) pixel coordinates (u, v) with the pinhole K."""
    p = np.asarray(points_cam, dtype=np.float64)
    uvw = p @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def check_intrinsics(K: np.ndarray) -> np.ndarray:
    """Validate a pinhole K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; return it as float64."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or np.any(K[2] != [0, 0, 1]):
        raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    return K
