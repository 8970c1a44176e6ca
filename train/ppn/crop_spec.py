"""Where the two-stage PPN's crops are cut, and the pose a crop's centre and size give (train.ppn.two_stage).

A crop is centred on a pixel uv with side CROP_MARGIN x the apparent size s (the projected model
diameter, pixels), its axes turned by an optional roll (a training augmentation: the view of a
camera rolled about the centre's ray). Its translation residual (CDPN's) is the centre's offset in
crop sides along the crop's axes and the log ratio of the sizes; the translation then follows from
the class's diameter d: t_z = f d / s with f = sqrt(f_x f_y), t_x and t_y from the centre (Eq. 3.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from train.ppn.crop_rotation import (
    CROP_MARGIN,
    crop_around,
    egocentric_to_allocentric,
    ray_rotation,
    rolled_allocentric,
)

__all__ = ["CropSpec", "translation_from_centre"]


@dataclass
class CropSpec:
    """Where stage 2's crops are cut: image_index (n,), K (n, 3, 3), centre uv (n, 2) and apparent size (n,),
    pixels, and roll (n,) radians or None (no turn; what prediction cuts)."""

    image_index: torch.Tensor
    K: torch.Tensor
    uv: torch.Tensor
    size: torch.Tensor
    roll: torch.Tensor | None = None

    def cut(self, images: torch.Tensor, crop_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(crops (n, 3, s, s), R_ray (n, 3, 3)): side CROP_MARGIN x the apparent size."""
        f = (self.K[:, 0, 0] * self.K[:, 1, 1]).sqrt()
        side = CROP_MARGIN * self.size / f
        return crop_around(images, self.image_index, self.K, self.uv, side, crop_size, self.roll)

    def allocentric(self, R: torch.Tensor) -> torch.Tensor:
        """(n, 3, 3) the allocentric rotation each crop shows of an instance with camera rotation R (n, 3, 3)."""
        R_ray = ray_rotation(self.K.double(), self.uv.double())
        R_allo = egocentric_to_allocentric(R.double(), R_ray)
        if self.roll is not None:
            R_allo = rolled_allocentric(R_allo, self.roll.double())
        return R_allo.to(R.dtype)

    def residual_targets(self, uv_true: torch.Tensor, size_true: torch.Tensor) -> torch.Tensor:
        """(n, 3): du, dv in crop sides (along the crop's x, y) and dlog s that take the crop to the truth."""
        side_px = CROP_MARGIN * self.size[:, None] * self._axis_scale()
        d_uv = (uv_true - self.uv) / side_px  # along the image axes, in crop sides
        if self.roll is not None:  # onto the turned crop's axes
            d_uv = _turned(d_uv, -self.roll)
        return torch.cat([d_uv, (size_true / self.size).log()[:, None]], dim=1)

    def apply_residual(self, residual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The corrected centre (n, 2) pixels and apparent size (n,) pixels (the inverse of `residual_targets`)."""
        side_px = CROP_MARGIN * self.size[:, None] * self._axis_scale()
        d_uv = residual[:, :2]
        if self.roll is not None:  # back from the turned crop's axes
            d_uv = _turned(d_uv, self.roll)
        return self.uv + d_uv * side_px, self.size * residual[:, 2].clamp(-2, 2).exp()

    def _axis_scale(self) -> torch.Tensor:
        """(n, 2) f_x / f and f_y / f: a crop square in the scene is f_x : f_y in pixels."""
        f = (self.K[:, 0, 0] * self.K[:, 1, 1]).sqrt()
        return torch.stack([self.K[:, 0, 0] / f, self.K[:, 1, 1] / f], dim=1)


def _turned(d: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """(n, 2) vectors d, each turned by its angle (radians): R(angle) d."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], dim=1)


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
