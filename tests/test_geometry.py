from __future__ import annotations

import numpy as np
from scipy import stats

from synthgen.core.geometry import (
    project_points,
    quaternion_to_rotation_matrix,
    random_rotations,
    rotation_matrix_to_quaternion,
)


def test_random_rotations_are_proper_rotations():
    R = random_rotations(np.random.default_rng(0), 500)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_random_rotation_angles_follow_the_haar_distribution():
    # Under the Haar measure the rotation angle has density (1 - cos a) / pi on [0, pi].
    R = random_rotations(np.random.default_rng(1), 20000)
    angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    cdf = lambda a: (a - np.sin(a)) / np.pi
    assert stats.kstest(angle, cdf).pvalue > 0.01
    # and the rotated z axis is uniform on the sphere: its z component is uniform in [-1, 1]
    assert stats.kstest(R[:, 2, 2], "uniform", args=(-1, 2)).pvalue > 0.01


def test_quaternion_round_trip_keeps_w_non_negative():
    R = random_rotations(np.random.default_rng(2), 100)
    q = rotation_matrix_to_quaternion(R)
    assert np.all(q[:, 0] >= 0)
    assert np.allclose(np.linalg.norm(q, axis=1), 1)
    assert np.allclose(quaternion_to_rotation_matrix(q), R, atol=1e-12)


def test_quaternion_convention_is_w_first():
    half = np.sqrt(0.5)
    R = quaternion_to_rotation_matrix(np.array([half, 0, 0, half]))  # 90 degrees about z
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])


def test_projection_uses_the_opencv_pinhole():
    K = np.array([[500.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    uv = project_points(np.array([[0.1, -0.2, 2.0]]), K)
    assert np.allclose(uv, [[320 + 500 * 0.05, 240 - 400 * 0.1]])
