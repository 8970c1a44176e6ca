"""Where the two-stage PPN's crops are cut, and the pose a crop's centre and size give (train.methods.two_stage).

A crop is centred on a pixel uv with side CROP_MARGIN x the apparent size s (the projected model
diameter, pixels). Its translation residual (CDPN's) is the centre's offset in crop sides and the
log ratio of the sizes; the translation then follows from the class's diameter d:
t_z = f d / s with f = sqrt(f_x f_y), t_x and t_y from the centre (Eq. 3.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from train.crop_rotation import CROP_MARGIN, crop_around

__all__ = ["CropSpec", "translation_from_centre"]


@dataclass
class CropSpec:
    """Where stage 2's crops are cut: image_index (n,), K (n, 3, 3), centre uv (n, 2) and apparent size (n,), pixels."""

    image_index: torch.Tensor
    K: torch.Tensor
    uv: torch.Tensor
    size: torch.Tensor

    def cut(self, images: torch.Tensor, crop_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(crops (n, 3, s, s), R_ray (n, 3, 3)): side CROP_MARGIN x the apparent size."""
        f = (self.K[:, 0, 0] * self.K[:, 1, 1]).sqrt()
        return crop_around(images, self.image_index, self.K, self.uv, CROP_MARGIN * self.size / f, crop_size)

    def residual_targets(self, uv_true: torch.Tensor, size_true: torch.Tensor) -> torch.Tensor:
        """(n, 3): du, dv in crop sides (x, y of the crop) and dlog s that take the crop to the truth."""
        side_px = CROP_MARGIN * self.size[:, None] * self._axis_scale()
        d_uv = (uv_true - self.uv) / side_px
        return torch.cat([d_uv, (size_true / self.size).log()[:, None]], dim=1)

    def apply_residual(self, residual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The corrected centre (n, 2) pixels and apparent size (n,) pixels."""
        side_px = CROP_MARGIN * self.size[:, None] * self._axis_scale()
        return self.uv + residual[:, :2] * side_px, self.size * residual[:, 2].clamp(-2, 2).exp()

    def _axis_scale(self) -> torch.Tensor:
        """(n, 2) f_x / f and f_y / f: a crop square in the scene is f_x : f_y in pixels."""
        f = (self.K[:, 0, 0] * self.K[:, 1, 1]).sqrt()
        return torch.stack([self.K[:, 0, 0] / f, self.K[:, 1, 1] / f], dim=1)


def translation_from_centre(
    K: torch.Tensor, uv: torch.Tensor, size: torch.Tensor, diameter: torch.Tensor
) -> torch.Tensor:
    """(n, 3) metres: t_z = f d / s (f = sqrt(f_x f_y)), then t_x, t_y from the centre (Eq. 3.1, skew included)."""
    f = (K[:, 0, 0] * K[:, 1, 1]).sqrt()
    tz = f * diameter / size.clamp_min(1e-6)
    fx, fy, px, py, skew = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 0, 1]
    ty = (uv[:, 1] - py) * tz / fy
    tx = (uv[:, 0] - px - skew * ty / tz) * tz / fx
    return torch.stack([tx, ty, tz], dim=1)
