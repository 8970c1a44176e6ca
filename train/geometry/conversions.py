"""Rotation conversions in torch: the representations the PPN can output and the rotation matrix.

Quaternions are (w, x, y, z) (docs/architecture.md, "Conventions"); the 6D representation is that of
Zhou et al., "On the Continuity of Rotation Representations in Neural Networks" (CVPR 2019): the
first two columns of R, (r_11, r_21, r_31, r_12, r_22, r_32), mapped back to a rotation by
Gram-Schmidt. Every function takes and returns batched tensors (any leading dims).
"""

from __future__ import annotations

import torch

__all__ = [
    "quaternion_to_rotation_matrix",
    "rotation_6d_to_rotation_matrix",
    "rotation_matrix_to_quaternion",
    "rotation_matrix_to_rotation_6d",
]

_EPS = 1e-8


def quaternion_to_rotation_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions (w, x, y, z), any norm -> (..., 3, 3) rotation matrices (normalised first)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)  # fmt: skip


def rotation_matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z) with w >= 0.

    Shepperd's method: of the four candidate formulas, the one dividing by the largest component is
    used, so the result is accurate for every rotation (180 degree turns included). Not meant to be
    differentiated (the trainer converts ground truth with it).
    """
    m = R.unbind(-1)  # columns; m[j][..., i] = R[..., i, j]
    m00, m10, m20 = m[0].unbind(-1)
    m01, m11, m21 = m[1].unbind(-1)
    m02, m12, m22 = m[2].unbind(-1)
    q_abs = (
        torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
        .clamp_min(0.0)
        .sqrt()
    )  # 2 |w|, 2 |x|, 2 |y|, 2 |z|
    candidates = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    ) / (2 * q_abs[..., None].clamp_min(0.1))  # row i: the quaternion scaled from component i
    best = q_abs.argmax(dim=-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    return torch.where(q[..., :1] < 0, -q, q)


def rotation_6d_to_rotation_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) 6D rotations (two 3-vectors a1, a2, any length) -> (..., 3, 3) rotation matrices.

    Gram-Schmidt (Zhou et al. 2019): b1 = a1 / |a1|, b2 = the unit part of a2 orthogonal to b1,
    b3 = b1 x b2; R = [b1 b2 b3] as columns, so R is orthonormal with det +1. Differentiable;
    (1, 0, 0, 0, 1, 0) is the identity.
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    a2 = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def rotation_matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 6) their 6D form: the first column, then the second."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)
