"""Applying MARN's pose residual to a pose, and the residual that maps one pose onto another.

MARN (train.marn.network) outputs a relative rotation quaternion delta_q (w, x, y, z) and a
relative translation (delta c_x, delta c_y, delta t_z) (method 3.2.4). The rotation update is
R_new = delta_R R in the camera frame in both modes, with delta_R = quaternion_to_rotation_matrix(delta_q)
(normalised first). The translation update has two modes:

- "deepim" (default): DeepIM's disentangled translation (Li et al., "DeepIM: Deep Iterative
  Matching for 6D Pose Estimation", ECCV 2018, section 3.3), with the centre shift in crop units:

      v_x = (c_x,new - c_x) / s,   v_y = (c_y,new - c_y) / s,   v_z = log(t_z / t_z,new)

  where (c_x, c_y) is the projection of the object origin t (pixels of the full image) and s is
  the side, in image pixels, of the square window the crops were cut from (before they were
  resampled to the network's crop size). So v = (1, 0) moves the centre right by one crop width,
  whatever the object's distance and the crop's resolution; v_z > 0 moves the object closer.
  DeepIM's paper writes the shift in pixels; dividing by the window side makes the targets the
  same for a near and a far object whose crops look alike.
- "plain": the method's literal update (3.2.4): c_new = c + delta_c in pixels of the full
  image, t_z,new = t_z + delta_t_z in metres.

Either way t_x and t_y follow from the new centre and depth through the pinhole model (Eq. 3.1):
t_x = (c_x - p_x) t_z / f_x, t_y = (c_y - p_y) t_z / f_y, and (c_x, c_y) = (f_x t_x / t_z + p_x,
f_y t_y / t_z + p_y) the other way (K without skew, docs/architecture.md "Conventions"; K[0, 1]
is not read). `apply_pose_delta` is torch, batched over any leading dims and differentiable;
`pose_delta` is its inverse, for training targets.
"""

from __future__ import annotations

import torch

from train.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion

__all__ = ["POSE_UPDATE_MODES", "apply_pose_delta", "pose_delta"]

POSE_UPDATE_MODES = ("deepim", "plain")


def _check(
    mode: str, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, crop_side: torch.Tensor | float | None
) -> None:
    if mode not in POSE_UPDATE_MODES:
        raise ValueError(f"mode must be one of {list(POSE_UPDATE_MODES)}, got {mode!r}")
    if R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,) or R.shape[:-2] != t.shape[:-1]:
        raise ValueError(
            "expected R (..., 3, 3) and t (..., 3) with the same leading dims, "
            f"got {tuple(R.shape)} and {tuple(t.shape)}"
        )
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be (..., 3, 3), got {tuple(K.shape)}")
    if mode == "deepim" and crop_side is None:
        raise ValueError(
            "mode 'deepim' needs crop_side, the side in image pixels of the window the crops were cut from "
            "(or use mode 'plain', whose centre shift is in pixels)"
        )


def _intrinsics(K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    return K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]


def _centre(t: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The projection (c_x, c_y) of the object origin t (..., 3), pixels."""
    fx, fy, px, py = _intrinsics(K)
    return fx * t[..., 0] / t[..., 2] + px, fy * t[..., 1] / t[..., 2] + py


def _side(crop_side: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(crop_side, dtype=like.dtype, device=like.device)


def apply_pose_delta(
    R: torch.Tensor,
    t: torch.Tensor,
    delta_quat: torch.Tensor,
    delta_t: torch.Tensor,
    K: torch.Tensor,
    mode: str = "deepim",
    crop_side: torch.Tensor | float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The refined pose (R_new, t_new) from a pose and MARN's residual (module docstring: the modes).

    Args:
        R: (..., 3, 3) the current rotation (model to camera).
        t: (..., 3) the current translation, metres, t_z > 0 (not checked: it is the pose being refined).
        delta_quat: (..., 4) the relative rotation (w, x, y, z), any norm (normalised here).
        delta_t: (..., 3) (v_x, v_y, v_z) in mode "deepim", (delta c_x px, delta c_y px, delta t_z m) in "plain".
        K: (..., 3, 3) or (3, 3) intrinsics in pixels.
        mode: "deepim" or "plain".
        crop_side: mode "deepim": s, the crop window's side in image pixels, (...) or a number.

    Returns:
        R_new (..., 3, 3) = delta_R R and t_new (..., 3), metres, in the dtype of the inputs.

    Raises:
        ValueError: unknown mode, bad shapes, or mode "deepim" without crop_side.
    """
    _check(mode, R, t, K, crop_side)
    if delta_quat.shape[-1:] != (4,) or delta_t.shape[-1:] != (3,):
        raise ValueError(
            "expected delta_quat (..., 4) and delta_t (..., 3), "
            f"got {tuple(delta_quat.shape)} and {tuple(delta_t.shape)}"
        )
    R_new = quaternion_to_rotation_matrix(delta_quat) @ R
    c_x, c_y = _centre(t, K)
    if mode == "deepim":
        side = _side(crop_side, t)
        c_x = c_x + delta_t[..., 0] * side
        c_y = c_y + delta_t[..., 1] * side
        z = t[..., 2] * torch.exp(-delta_t[..., 2])
    else:
        c_x = c_x + delta_t[..., 0]
        c_y = c_y + delta_t[..., 1]
        z = t[..., 2] + delta_t[..., 2]
    fx, fy, px, py = _intrinsics(K)
    t_new = torch.stack([(c_x - px) * z / fx, (c_y - py) * z / fy, z], dim=-1)
    return R_new, t_new


def pose_delta(
    R: torch.Tensor,
    t: torch.Tensor,
    R_target: torch.Tensor,
    t_target: torch.Tensor,
    K: torch.Tensor,
    mode: str = "deepim",
    crop_side: torch.Tensor | float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The residual (delta_quat, delta_t) that `apply_pose_delta` turns (R, t) into (R_target, t_target) with.

    MARN's training target: (R, t) the perturbed (or current) pose, (R_target, t_target) the
    ground truth. delta_quat is the unit quaternion of R_target R^T with w >= 0; delta_t is
    (v_x, v_y, v_z) in mode "deepim", (delta c_x px, delta c_y px, delta t_z m) in "plain".

    Args:
        R, t: (..., 3, 3) and (..., 3) the pose to start from, metres.
        R_target, t_target: (..., 3, 3) and (..., 3) the pose to reach, metres.
        K: (..., 3, 3) or (3, 3) intrinsics in pixels.
        mode: "deepim" or "plain".
        crop_side: mode "deepim": s, the crop window's side in image pixels, (...) or a number.

    Returns:
        delta_quat (..., 4) and delta_t (..., 3).

    Raises:
        ValueError: unknown mode, bad shapes, mode "deepim" without crop_side, or a depth t_z <= 0.
    """
    _check(mode, R, t, K, crop_side)
    _check(mode, R_target, t_target, K, crop_side)
    if bool((t[..., 2] <= 0).any()) or bool((t_target[..., 2] <= 0).any()):
        raise ValueError(
            "pose_delta needs both poses in front of the camera (t_z > 0), got min t_z "
            f"{t[..., 2].min().item():g} and min target t_z {t_target[..., 2].min().item():g}"
        )
    delta_quat = rotation_matrix_to_quaternion(R_target @ R.transpose(-1, -2))
    c_x, c_y = _centre(t, K)
    g_x, g_y = _centre(t_target, K)
    if mode == "deepim":
        side = _side(crop_side, t)
        delta_t = torch.stack([(g_x - c_x) / side, (g_y - c_y) / side, torch.log(t[..., 2] / t_target[..., 2])], dim=-1)
    else:
        delta_t = torch.stack([g_x - c_x, g_y - c_y, t_target[..., 2] - t[..., 2]], dim=-1)
    return delta_quat, delta_t
