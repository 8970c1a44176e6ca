"""Crop windows around a pose estimate, their intrinsics, the image crops and the method's box mask.

A refinement network (MARN) compares the image with a render of the object at the current pose
estimate (R, t). Both look through the same square window of the image, resampled to S x S pixels:

- "zoom" (the default; DeepIM, CosyPose): centred on the projection of t, the object's centre, and
  just wide enough to hold the projected model bounding box (its 8 corners) with a margin: side =
  2 `ZOOM_MARGIN` max(|x0 - u_c|, |x1 - u_c|, |y0 - v_c|, |y1 - v_c|) for the box (x0, y0, x1, y1)
  and centre (u_c, v_c), CosyPose's `deepim_boxes` for a square crop. When the centre is the box's
  own centre this is `ZOOM_MARGIN` x the box's longer side.
- "fixed" (the method's): a window of `FIXED_SIDE_PX` image pixels centred on the projection of t.

Pixel convention (docs/architecture.md, "Conventions"): pixel (u, v) integer at pixel centres, so
pixel i spans [i - 1/2, i + 1/2], and grid_sample's normalised x (align_corners=False) is
(2 u + 1) / W - 1. A window of side w (image pixels) centred on (u_c, v_c) covers
[u_c - w / 2, u_c + w / 2]; crop pixel j covers [j - 1/2, j + 1/2] of the crop. With s = S / w,
image point u lands at crop coordinate

    u' = s (u - u_c + w / 2) - 1/2,

so the crop's intrinsics are K_crop = A K with A = [[s, 0, s (w / 2 - u_c) - 1/2],
[0, s, s (w / 2 - v_c) - 1/2], [0, 0, 1]]: f'_x = s f_x, f'_y = s f_y, c'_x = s (c_x - u_c + w / 2)
- 1/2 (and likewise c'_y). For a window whose top-left pixel centre is u_0 = u_c - w / 2 + 1/2
that is c'_x = s (c_x - u_0) + (s - 1) / 2.

The method's mask (`box_mask`, `mask_crops`): crop pixels whose centre lies outside the projected
box padded by `MASK_PAD_PX` image pixels (s `MASK_PAD_PX` crop pixels) are set to 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from train.geometry.camera import project

__all__ = [
    "FIXED_SIDE_PX",
    "MASK_PAD_PX",
    "WINDOWS",
    "ZOOM_MARGIN",
    "CropWindows",
    "box_mask",
    "crop_intrinsics",
    "crop_windows",
    "cut_crops",
    "image_to_crop",
    "mask_crops",
]

WINDOWS = ("zoom", "fixed")
ZOOM_MARGIN = 1.4  # zoom window half-side / the box's largest distance from the centre (DeepIM, CosyPose)
FIXED_SIDE_PX = 256.0  # the fixed window's side, image pixels
MASK_PAD_PX = 10.0  # the mask's padding around the projected box, image pixels
MIN_DEPTH_M = 1e-6  # depths are clamped to this before dividing (as train.ppn.decode.projected_boxes)
MIN_SIDE_PX = 1.0  # a zoom window never shrinks below this (a degenerate box)


@dataclass(frozen=True)
class CropWindows:
    """B square windows of an image and the S x S crops they become.

    Attributes:
        centre: (B, 2) window centres (u, v), image pixels: the projection of t.
        side: (B,) window sides, image pixels.
        box: (B, 4) the projected model bounding box (x0, y0, x1, y1), image pixels.
        K_crop: (B, 3, 3) the crops' intrinsics (module docstring).
        size: S, the crop side in crop pixels.
    """

    centre: torch.Tensor
    side: torch.Tensor
    box: torch.Tensor
    K_crop: torch.Tensor
    size: int

    @property
    def scale(self) -> torch.Tensor:
        """(B,) crop pixels per image pixel, S / side."""
        return self.size / self.side


def _batched_K(K: torch.Tensor, batch: int) -> torch.Tensor:
    if K.shape == (3, 3):
        return K.expand(batch, 3, 3)
    if K.shape != (batch, 3, 3):
        raise ValueError(f"K must be (3, 3) or (B, 3, 3) with B = {batch}, got {tuple(K.shape)}")
    return K


def crop_intrinsics(K: torch.Tensor, centre: torch.Tensor, side: torch.Tensor, size: int) -> torch.Tensor:
    """(B, 3, 3) intrinsics of S x S crops of square windows (module docstring): K_crop = A K.

    Args:
        K: (3, 3) or (B, 3, 3) image intrinsics, pixels.
        centre: (B, 2) window centres (u, v), image pixels.
        side: (B,) window sides, image pixels, > 0.
        size: S, the crop side in pixels.

    Raises:
        ValueError: for a size below 1 or shapes that do not match.
    """
    if size < 1:
        raise ValueError(f"size must be >= 1 crop pixel, got {size}")
    if centre.ndim != 2 or centre.shape[1] != 2 or side.shape != centre.shape[:1]:
        raise ValueError(f"centre must be (B, 2) and side (B,), got {tuple(centre.shape)} and {tuple(side.shape)}")
    K = _batched_K(K, len(centre))
    s = size / side
    A = torch.zeros(len(centre), 3, 3, dtype=K.dtype, device=K.device)
    A[:, 0, 0] = s
    A[:, 1, 1] = s
    A[:, 0, 2] = s * (side / 2 - centre[:, 0]) - 0.5
    A[:, 1, 2] = s * (side / 2 - centre[:, 1]) - 0.5
    A[:, 2, 2] = 1.0
    return A @ K


def crop_windows(
    R: torch.Tensor,
    t: torch.Tensor,
    K: torch.Tensor,
    box_corners: torch.Tensor,
    size: int,
    window: str = "zoom",
    fixed_side: float = FIXED_SIDE_PX,
    margin: float = ZOOM_MARGIN,
) -> CropWindows:
    """The crop windows of B pose estimates (module docstring).

    Args:
        R: (B, 3, 3) rotations, model -> camera.
        t: (B, 3) translations, metres, z > 0.
        K: (3, 3) or (B, 3, 3) image intrinsics, pixels.
        box_corners: (8, 3) or (B, 8, 3) model bounding-box corners, metres
            (train.data.objects.ObjectClass.box_corners).
        size: S, the crop side in pixels.
        window: "zoom" (box with margin) or "fixed" (`fixed_side` image pixels).
        fixed_side: the fixed window's side, image pixels.
        margin: the zoom window's margin around the projected box.

    Returns:
        CropWindows with centre, side, projected box and K_crop.

    Raises:
        ValueError: for an unknown window, a non-positive side or margin, or mismatched shapes.
    """
    if window not in WINDOWS:
        raise ValueError(f"window must be one of {WINDOWS}, got {window!r}")
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (len(R), 3):
        raise ValueError(f"R must be (B, 3, 3) and t (B, 3), got {tuple(R.shape)} and {tuple(t.shape)}")
    if box_corners.shape not in ((8, 3), (len(R), 8, 3)):
        raise ValueError(f"box_corners must be (8, 3) or (B, 8, 3) with B = {len(R)}, got {tuple(box_corners.shape)}")
    if not fixed_side > 0:
        raise ValueError(f"fixed_side must be > 0 image pixels, got {fixed_side}")
    if not margin > 0:
        raise ValueError(f"margin must be > 0 (the method's zoom uses {ZOOM_MARGIN}), got {margin}")
    K = _batched_K(K, len(R))
    cam = box_corners.to(R.dtype) @ R.transpose(1, 2) + t.unsqueeze(1)  # (B, 8, 3)
    uv = project(cam, K.unsqueeze(1), min_depth=MIN_DEPTH_M)
    box = torch.cat([uv.min(dim=1).values, uv.max(dim=1).values], dim=1)
    centre = project(t, K, min_depth=MIN_DEPTH_M)
    if window == "zoom":
        reach = (box - centre.repeat(1, 2)).abs().max(dim=1).values
        side = (2 * margin * reach).clamp_min(MIN_SIDE_PX)
    else:
        side = torch.full_like(centre[:, 0], float(fixed_side))
    return CropWindows(centre, side, box, crop_intrinsics(K, centre, side, size), int(size))


def image_to_crop(uv: torch.Tensor, windows: CropWindows) -> torch.Tensor:
    """(B, N, 2) image pixel coordinates -> crop pixel coordinates, u' = s (u - u_c + w / 2) - 1/2."""
    s = windows.scale[:, None, None]
    return s * (uv - windows.centre[:, None] + windows.side[:, None, None] / 2) - 0.5


def cut_crops(images: torch.Tensor, windows: CropWindows, image_index: torch.Tensor | None = None) -> torch.Tensor:
    """(B, C, S, S) crops of the windows: bilinear, zeros outside the image (grid_sample).

    Args:
        images: (N, C, H, W) uint8 (0..255) or float images.
        windows: B windows (`crop_windows`).
        image_index: (B,) int64, the image of each window; default window b in image b (N = B).

    Returns:
        crops in the images' float dtype and units; float32 in [0, 1] for uint8 images.

    Raises:
        ValueError: when images is not (N, C, H, W) or image_index is missing and N != B.
    """
    if images.ndim != 4:
        raise ValueError(f"images must be (N, C, H, W), got {tuple(images.shape)}")
    B = len(windows.side)
    if image_index is None:
        if len(images) != B:
            raise ValueError(f"images: {len(images)} images for {B} windows (pass image_index)")
        image_index = torch.arange(B, device=images.device)
    H, W = images.shape[-2:]
    src = images[image_index]
    src = src.float() / 255.0 if src.dtype == torch.uint8 else src
    if not src.is_floating_point():
        src = src.float()
    theta = torch.zeros(B, 2, 3, dtype=src.dtype, device=images.device)
    theta[:, 0, 0] = windows.side / W
    theta[:, 1, 1] = windows.side / H
    theta[:, 0, 2] = (2 * windows.centre[:, 0] + 1) / W - 1
    theta[:, 1, 2] = (2 * windows.centre[:, 1] + 1) / H - 1
    grid = F.affine_grid(theta, [B, src.shape[1], windows.size, windows.size], align_corners=False)
    return F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def box_mask(windows: CropWindows, pad: float = MASK_PAD_PX) -> torch.Tensor:
    """(B, 1, S, S) bool: True where the crop pixel's centre lies inside the projected box padded by `pad`.

    Args:
        windows: B windows (`crop_windows`).
        pad: the padding, image pixels (s `pad` crop pixels).

    Raises:
        ValueError: for a negative pad.
    """
    if pad < 0:
        raise ValueError(f"pad must be >= 0 image pixels, got {pad}")
    corners = image_to_crop(windows.box.view(-1, 2, 2), windows)  # (B, 2, 2): (x0, y0), (x1, y1)
    p = (pad * windows.scale)[:, None]
    lo, hi = corners[:, 0] - p, corners[:, 1] + p  # (B, 2)
    j = torch.arange(windows.size, dtype=lo.dtype, device=lo.device)
    inside_x = (j[None] >= lo[:, :1]) & (j[None] <= hi[:, :1])  # (B, S)
    inside_y = (j[None] >= lo[:, 1:]) & (j[None] <= hi[:, 1:])
    return (inside_y[:, :, None] & inside_x[:, None, :]).unsqueeze(1)


def mask_crops(crops: torch.Tensor, windows: CropWindows, pad: float = MASK_PAD_PX) -> torch.Tensor:
    """(B, C, S, S) crops with pixels outside the padded projected box set to 0 (the method's mask)."""
    return crops * box_mask(windows, pad).to(crops.dtype)
