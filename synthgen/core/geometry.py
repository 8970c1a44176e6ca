"""Rigid-body geometry in the OpenCV camera convention (DESIGN.md, "Conventions").

x_cam = R x_model + t; pixel (u, v) is the integer coordinate of a pixel centre;
quaternions are (w, x, y, z), unit, w >= 0. Lengths in metres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "BOX_EDGES",
    "NEAR_M",
    "box_corners",
    "check_intrinsics",
    "project_points",
    "project_segments",
    "quaternion_to_rotation_matrix",
    "random_rotations",
    "rotate_poses",
    "rotation_about_optical_axis",
    "rotation_matrix_to_quaternion",
    "transform_points",
]

# Corner i of the box has x = max if bit 0 is set, y = max if bit 1, z = max if bit 2;
# the 12 edges join corners that differ in exactly one bit.
BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1
)
NEAR_M = 1e-3  # segments are cut at z = 1 mm in front of the camera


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


def rotation_about_optical_axis(angle_deg: float) -> np.ndarray:
    """Rz(a) = [[cos a, -sin a, 0], [sin a, cos a, 0], [0, 0, 1]], (3, 3) float64 (a in degrees)."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_poses(Rz: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses after the camera-frame rotation Rz: R' = Rz R, t' = Rz t.

    Args:
        Rz: (3, 3). R: (3, 3) or (n, 3, 3). t: (3,) or (n, 3), metres.
    """
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    return Rz @ R, t @ Rz.T


def box_corners(lo: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(8, 3) float64 corners of the axis-aligned box [lo, lo + size].

    Corner i takes max x if bit 0 of i is set, max y if bit 1, max z if bit 2 (see BOX_EDGES).
    """
    bits = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1
    return np.asarray(lo, dtype=np.float64) + bits * np.asarray(size, dtype=np.float64)


def _clip_near(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The part of 3D segment pq with z >= NEAR_M (camera frame), or None."""
    if p[2] < NEAR_M and q[2] < NEAR_M:
        return None
    if p[2] < NEAR_M:
        p = p + (q - p) * (NEAR_M - p[2]) / (q[2] - p[2])
    elif q[2] < NEAR_M:
        q = q + (p - q) * (NEAR_M - q[2]) / (p[2] - q[2])
    return p, q


def _clip_rect(a: np.ndarray, b: np.ndarray, width: float, height: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Liang-Barsky: the part of 2D segment ab inside [0, width] x [0, height], or None."""
    d = b - a
    t0, t1 = 0.0, 1.0
    for p, q in ((-d[0], a[0]), (d[0], width - a[0]), (-d[1], a[1]), (d[1], height - a[1])):
        if p == 0:
            if q < 0:
                return None
            continue
        r = q / p
        if p < 0:
            t0 = max(t0, r)
        else:
            t1 = min(t1, r)
        if t0 > t1:
            return None
    return a + t0 * d, a + t1 * d


def project_segments(points_cam: np.ndarray, pairs: Sequence[tuple[int, int]], K: np.ndarray, scale: float,
                 size: tuple[int, int]) -> list[tuple[tuple[float, float], tuple[float, float]] | None]:  # fmt: skip
    """Camera-frame segments -> tile-pixel segments, clipped at the near plane and the tile; None if hidden.

    A pixel centre (u, v) of the image lands on (u + 0.5) * scale - 0.5 in the tile.
    """
    out = []
    for i, j in pairs:
        cut = _clip_near(points_cam[i], points_cam[j])
        if cut is None:
            out.append(None)
            continue
        uv = np.stack(cut) @ K.T
        uv = (uv[:, :2] / uv[:, 2:3] + 0.5) * scale - 0.5
        seg = _clip_rect(uv[0], uv[1], size[0] - 1, size[1] - 1)
        out.append(None if seg is None else (tuple(seg[0]), tuple(seg[1])))
    return out
