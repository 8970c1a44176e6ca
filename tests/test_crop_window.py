"""Crop windows: intrinsics that agree with the resampled crop, the zoom margin, the box mask."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from synthgen.core.geometry import random_rotations
from train.geometry.camera import project
from train.marn.crop_window import (
    FIXED_SIDE_PX,
    MASK_PAD_PX,
    ZOOM_MARGIN,
    box_mask,
    crop_windows,
    cut_crops,
    image_to_crop,
    mask_crops,
)

H, W = 240, 320
K_SQUARE = torch.tensor([[400.0, 0.0, 159.5], [0.0, 400.0, 119.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
K_RESIZED = torch.tensor([[500.0, 0.0, 163.0], [0.0, 350.0, 117.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
HALF = torch.tensor([0.02, 0.015, 0.01], dtype=torch.float64)  # a 4 x 3 x 2 cm box
CORNERS = torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=torch.float64) * HALF


def _poses(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    R = torch.tensor(np.stack([random_rotations(rng) for _ in range(n)]))
    t = torch.tensor(rng.uniform([-0.04, -0.03, 0.45], [0.04, 0.03, 0.7], (n, 3)))
    return R, t


def _ramp_image() -> torch.Tensor:
    """(1, 2, H, W): channel 0 holds each pixel's u, channel 1 its v (bilinear sampling is exact on it)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    return torch.stack([u, v])[None]


@pytest.mark.parametrize("window", ["zoom", "fixed"])
@pytest.mark.parametrize("K", [K_SQUARE, K_RESIZED], ids=["square", "fx!=fy"])
def test_a_point_projected_with_K_crop_lands_where_its_image_projection_lands_in_the_crop(window, K):
    R, t = _poses(6)
    windows = crop_windows(R, t, K, CORNERS, size=48, window=window, fixed_side=96.0)
    crops = cut_crops(_ramp_image().expand(6, -1, -1, -1).double(), windows)  # each crop pixel: its image (u, v)
    rng = np.random.default_rng(1)
    points = CORNERS[None] * torch.tensor(rng.uniform(-0.8, 0.8, (6, 8, 3))) @ R.transpose(1, 2) + t[:, None]
    uv_image = project(points, K)
    uv_crop = project(points, windows.K_crop[:, None])
    # sample the crop at the K_crop projection: bilinear on the ramp returns the image point it shows
    S = windows.size
    grid = torch.stack([(2 * uv_crop[..., 0] + 1) / S - 1, (2 * uv_crop[..., 1] + 1) / S - 1], -1)[:, None]
    seen = F.grid_sample(crops, grid, mode="bilinear", align_corners=False)[:, :, 0].transpose(1, 2)
    inside = ((uv_crop > 0) & (uv_crop < S - 1)).all(-1) & ((uv_image > 0) & (uv_image < W - 1)).all(-1)
    assert inside.sum() >= 30
    torch.testing.assert_close(seen[inside], uv_image[inside], atol=1e-6, rtol=0)
    torch.testing.assert_close(image_to_crop(uv_image, windows), uv_crop, atol=1e-9, rtol=0)


def test_the_window_centre_is_the_projected_object_centre_and_the_fixed_side_is_in_image_pixels():
    R, t = _poses(4)
    windows = crop_windows(R, t, K_RESIZED, CORNERS, size=32, window="fixed")
    torch.testing.assert_close(windows.centre, project(t, K_RESIZED))
    torch.testing.assert_close(windows.side, torch.full((4,), FIXED_SIDE_PX, dtype=torch.float64))
    # the centre is the centre of the crop, (S - 1) / 2 in crop pixels
    torch.testing.assert_close(project(t, windows.K_crop), torch.full((4, 2), 15.5, dtype=torch.float64))


def test_the_zoom_window_holds_the_projected_box_with_the_margin():
    R, t = _poses(32, seed=3)
    windows = crop_windows(R, t, K_RESIZED, CORNERS, size=64)
    uv = project(CORNERS[None] @ R.transpose(1, 2) + t[:, None], K_RESIZED)
    reach = (uv - windows.centre[:, None]).abs().amax(dim=(1, 2))  # farthest corner from the centre, per axis
    torch.testing.assert_close(windows.side / 2, ZOOM_MARGIN * reach)
    crop_uv = image_to_crop(uv, windows)
    S = windows.size
    margin_px = (ZOOM_MARGIN - 1) * reach * windows.scale  # crop pixels between the box and the window edge
    assert (crop_uv.amin(dim=(1, 2)) >= -0.5 + margin_px - 1e-6).all()
    assert (crop_uv.amax(dim=(1, 2)) <= S - 0.5 - margin_px + 1e-6).all()


def test_the_mask_zeroes_the_crop_outside_the_padded_box_and_keeps_it_inside():
    R, t = _poses(5, seed=4)
    windows = crop_windows(R, t, K_SQUARE, CORNERS, size=64, window="fixed", fixed_side=160.0)
    crops = mask_crops(torch.ones(5, 3, 64, 64, dtype=torch.float64), windows)
    # each crop pixel centre, back in image pixels: u = u_c - w / 2 + (j + 1/2) / s
    j = torch.arange(64, dtype=torch.float64)
    u = windows.centre[:, :1] - windows.side[:, None] / 2 + (j + 0.5) / windows.scale[:, None]
    v = windows.centre[:, 1:] - windows.side[:, None] / 2 + (j + 0.5) / windows.scale[:, None]
    box = windows.box
    in_u = (u >= box[:, :1] - MASK_PAD_PX) & (u <= box[:, 2:3] + MASK_PAD_PX)
    in_v = (v >= box[:, 1:2] - MASK_PAD_PX) & (v <= box[:, 3:4] + MASK_PAD_PX)
    expected = (in_v[:, :, None] & in_u[:, None, :]).double()
    assert 0 < expected.mean() < 1
    torch.testing.assert_close(crops, expected[:, None].expand(-1, 3, -1, -1))
    assert box_mask(windows, pad=0).sum() < box_mask(windows).sum()


def test_bad_arguments_are_refused_naming_the_argument():
    R, t = _poses(2)
    with pytest.raises(ValueError, match="window must be one of"):
        crop_windows(R, t, K_SQUARE, CORNERS, 32, window="tight")
    with pytest.raises(ValueError, match="K must be"):
        crop_windows(R, t, K_SQUARE[None].expand(3, 3, 3), CORNERS, 32)
    with pytest.raises(ValueError, match="box_corners must be"):
        crop_windows(R, t, K_SQUARE, CORNERS[:4], 32)
