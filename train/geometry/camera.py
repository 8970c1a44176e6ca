"""The trainer's torch pinhole projection: the torch twin of synthgen.core.geometry.project_points.

NumPy code in train projects with synthgen.core.geometry.project_points; code that must stay in
torch (batched, on the device, or differentiable) uses `project` here. Camera frame and pixel
convention as in docs/architecture.md, "Conventions": x_cam = R x + t, u = f_x x / z + c_x with
integer pixel centres.
"""

from __future__ import annotations

import torch

__all__ = ["project"]


def project(points: torch.Tensor, K: torch.Tensor, min_depth: float = 1e-9) -> torch.Tensor:
    """Camera points -> pixel coordinates (u, v) with the pinhole K.

    Args:
        points: (..., 3) camera-frame points, metres.
        K: (..., 3, 3) intrinsics in pixels, broadcastable against points' leading dims (a single
            (3, 3) K serves every point).
        min_depth: the depth (metres) is clamped to at least this before the division, so a point
            at or behind the camera gives a finite (meaningless) value instead of inf / NaN.

    Returns:
        (..., 2) pixel coordinates, in the dtype of the inputs.
    """
    uvw = (K @ points.unsqueeze(-1)).squeeze(-1)
    return uvw[..., :2] / uvw[..., 2:3].clamp_min(min_depth)
