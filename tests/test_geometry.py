from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from synthgen.core.geometry import (
    augmented_camera,
    project_points,
    project_segments,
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


def test_projection_takes_any_leading_shape_bit_identically():
    K = np.array([[500.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    points = np.random.default_rng(3).uniform([-0.2, -0.2, 0.5], [0.2, 0.2, 2.0], (4, 5, 3))
    flat = project_points(points.reshape(-1, 3), K)
    assert project_points(points, K).shape == (4, 5, 2)
    assert np.array_equal(project_points(points, K).reshape(-1, 2), flat)
    assert np.array_equal(project_points(points[1, 2], K), flat[7])
    # project_segments shares the projection: an unclipped segment ends where its points project.
    (seg,) = project_segments(points[0, :2], [(0, 1)], K, 0.5, (10_000, 10_000))
    np.testing.assert_allclose(np.array(seg), (flat[:2] + 0.5) * 0.5 - 0.5, atol=1e-9)


def test_augmented_camera_shift_moves_the_principal_point_and_rotation_keeps_k():
    K = np.array([[520.0, 0, 142.3], [0, 410.0, 131.7], [0, 0, 1]])
    M, K_new, Rz = augmented_camera(K, rotate_deg=0.0, shift_px=(7, -3))
    assert np.array_equal(K_new, [[520.0, 0, 149.3], [0, 410.0, 128.7], [0, 0, 1]])
    assert np.array_equal(Rz, np.eye(3)) and np.allclose(M, [[1, 0, 7], [0, 1, -3], [0, 0, 1]])
    M, K_new, Rz = augmented_camera(K, rotate_deg=25.0)
    assert np.array_equal(K_new, K)
    X = np.array([0.03, -0.02, 0.4])
    p = M @ np.append(project_points(X, K), 1.0)
    np.testing.assert_allclose(p[:2] / p[2], project_points(Rz @ X, K_new), atol=1e-9)
    with pytest.raises(ValueError, match="integers"):
        augmented_camera(K, shift_px=(0.5, 0))
    with pytest.raises(ValueError, match="width"):
        augmented_camera(K, flip=True)
    _, K_flip, _ = augmented_camera(K, flip=True, width=320)
    assert K_flip[0, 2] == 320 - 1 - K[0, 2] and K_flip[0, 0] == K[0, 0]
