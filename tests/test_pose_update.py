"""train.marn.pose_update: MARN's residual applied to a pose, and the residual between two poses."""

from __future__ import annotations

import math

import pytest
import torch

from train.geometry.conversions import quaternion_to_rotation_matrix
from train.marn.pose_update import POSE_UPDATE_MODES, apply_pose_delta, pose_delta

# Non-square pixels and an off-centre principal point, so f_x / f_y and p_x / p_y mix-ups show.
K = torch.tensor([[600.0, 0.0, 330.0], [0.0, 450.0, 250.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
N_POSES = 16
IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)


def random_poses(seed: int, n: int = N_POSES) -> tuple[torch.Tensor, torch.Tensor]:
    """Random rotations and translations with centres well off the principal point, 0.3 to 1.5 m away."""
    gen = torch.Generator().manual_seed(seed)
    R = quaternion_to_rotation_matrix(torch.randn(n, 4, generator=gen, dtype=torch.float64))
    z = 0.3 + 1.2 * torch.rand(n, generator=gen, dtype=torch.float64)
    xy = (torch.rand(n, 2, generator=gen, dtype=torch.float64) - 0.5) * z[:, None]
    return R, torch.cat([xy, z[:, None]], dim=1)


def crop_sides(seed: int, n: int = N_POSES) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return 60.0 + 240.0 * torch.rand(n, generator=gen, dtype=torch.float64)


@pytest.mark.parametrize("mode", POSE_UPDATE_MODES)
@pytest.mark.parametrize("per_pose_K", [False, True])
def test_delta_applied_to_the_old_pose_gives_the_target(mode, per_pose_K):
    R_old, t_old = random_poses(0)
    R_gt, t_gt = random_poses(1)
    intrinsics = K.expand(N_POSES, 3, 3) if per_pose_K else K
    side = crop_sides(2) if mode == "deepim" else None
    delta_quat, delta_t = pose_delta(R_old, t_old, R_gt, t_gt, intrinsics, mode=mode, crop_side=side)
    R_new, t_new = apply_pose_delta(R_old, t_old, delta_quat, delta_t, intrinsics, mode=mode, crop_side=side)
    torch.testing.assert_close(R_new, R_gt, rtol=0, atol=1e-9)
    torch.testing.assert_close(t_new, t_gt, rtol=0, atol=1e-9)


@pytest.mark.parametrize("mode", POSE_UPDATE_MODES)
def test_zero_delta_leaves_the_pose_unchanged(mode):
    R, t = random_poses(3)
    delta_quat = torch.tensor(IDENTITY_QUAT, dtype=torch.float64).expand(N_POSES, 4)
    R_new, t_new = apply_pose_delta(R, t, delta_quat, torch.zeros(N_POSES, 3, dtype=torch.float64), K, mode, 128.0)
    torch.testing.assert_close(R_new, R, rtol=0, atol=1e-12)
    torch.testing.assert_close(t_new, t, rtol=0, atol=1e-12)


def test_plain_shift_of_10_px_at_half_a_metre_moves_tx_by_1_cm():
    K_500 = torch.tensor([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    t = torch.tensor([[0.03, -0.02, 0.5]], dtype=torch.float64)
    delta_t = torch.tensor([[10.0, 0.0, 0.0]], dtype=torch.float64)
    identity = torch.tensor([IDENTITY_QUAT], dtype=torch.float64)
    _, t_new = apply_pose_delta(torch.eye(3, dtype=torch.float64)[None], t, identity, delta_t, K_500, mode="plain")
    torch.testing.assert_close(t_new - t, torch.tensor([[0.01, 0.0, 0.0]], dtype=torch.float64), rtol=0, atol=1e-12)


def test_deepim_units_are_crop_sides_and_log_depth_ratio():
    t = torch.tensor([[0.1, 0.05, 1.0]], dtype=torch.float64)
    identity = torch.tensor([IDENTITY_QUAT], dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64)[None]
    # v_x = 1: the centre moves right by one crop side, 200 px; the depth stays.
    _, shifted = apply_pose_delta(
        R, t, identity, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), K, "deepim", 200.0
    )
    torch.testing.assert_close(shifted, torch.tensor([[0.1 + 200.0 / 600.0, 0.05, 1.0]], dtype=torch.float64))
    # v_z = log 2 = log(z_old / z_new): half the depth on the same ray (the centre does not move).
    _, closer = apply_pose_delta(
        R, t, identity, torch.tensor([[0.0, 0.0, math.log(2.0)]], dtype=torch.float64), K, "deepim", 200.0
    )
    torch.testing.assert_close(closer, t / 2)


def test_rotation_delta_is_applied_on_the_left_in_the_camera_frame():
    half = math.sqrt(0.5)
    about_z = torch.tensor([[half, 0.0, 0.0, half]], dtype=torch.float64)  # 90 degrees about the camera's z
    about_x = quaternion_to_rotation_matrix(torch.tensor([[half, half, 0.0, 0.0]], dtype=torch.float64))
    t = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    R_new, _ = apply_pose_delta(about_x, t, about_z, torch.zeros(1, 3, dtype=torch.float64), K, "plain")
    expected = quaternion_to_rotation_matrix(about_z) @ about_x
    torch.testing.assert_close(R_new, expected)
    assert not torch.allclose(R_new, about_x @ quaternion_to_rotation_matrix(about_z))


@pytest.mark.parametrize("mode", POSE_UPDATE_MODES)
def test_apply_pose_delta_is_differentiable_in_the_delta(mode):
    R, t = random_poses(4, n=3)
    gen = torch.Generator().manual_seed(5)
    delta_quat = (
        torch.tensor(IDENTITY_QUAT, dtype=torch.float64) + 0.1 * torch.randn(3, 4, generator=gen, dtype=torch.float64)
    ).requires_grad_()
    delta_t = (0.05 * torch.randn(3, 3, generator=gen, dtype=torch.float64)).requires_grad_()

    def update(q: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return apply_pose_delta(R, t, q, d, K, mode=mode, crop_side=150.0)

    assert torch.autograd.gradcheck(update, (delta_quat, delta_t))


def test_deepim_mode_without_crop_side_raises():
    R, t = random_poses(6, n=1)
    with pytest.raises(ValueError, match="mode 'deepim' needs crop_side"):
        apply_pose_delta(
            R, t, torch.tensor([IDENTITY_QUAT], dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64), K
        )


def test_pose_delta_rejects_a_pose_behind_the_camera():
    R, t = random_poses(7, n=2)
    behind = t.clone()
    behind[1, 2] = -0.5
    with pytest.raises(ValueError, match=r"t_z > 0"):
        pose_delta(R, t, R, behind, K, mode="plain")
