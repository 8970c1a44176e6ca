"""Per-sample image transforms for training: the network-input resize and online augmentation.

Both act on a decoded sample (train.data.decoded.ArraySample: uint8 image, K, poses) before it becomes
tensors, and both are pose-exact: they change only the image and the intrinsics K, never a
pose, so every annotation stays true.

- `resize_to_input`: the (anisotropic) resize to the network's square input (416x416 for the
  full PPN, section 3.4.3), K updated for the pixel-centre convention (docs/architecture.md,
  "Conventions"). `InputResize` is the same as a ShardStream transform.
- `OnlineAugment`: draw, then apply (torchvision-v2 style): a random crop window (shift and
  zoom, taken as a change of K) and colour jitter (brightness, contrast, saturation, hue). A crop
  is only accepted when every object centre stays inside the window (the Eq. 3.12 in-view
  condition the generator enforced still holds). Horizontal flips are not offered: a mirrored
  image of a chiral object (a die's pips, an animal) shows no rotation of the model, so no pose
  is consistent with it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from synthgen.core.geometry import project_points
from train.data.decoded import ArraySample

__all__ = [
    "AugmentParams",
    "InputResize",
    "OnlineAugment",
    "crop_and_resize",
    "object_centres_px",
    "resize_batch_to_input",
    "resize_to_input",
    "window_intrinsics",
]


def object_centres_px(K: np.ndarray, poses: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(N, 2) float64 projections (u, v) of the model origins (the PPN's object centres, Eq. 3.1)."""
    if not poses:
        return np.zeros((0, 2))
    return project_points(np.stack([np.asarray(p[1], np.float64) for p in poses]), K)


def window_intrinsics(K: np.ndarray, window: tuple[float, float, float, float], size: tuple[int, int]) -> np.ndarray:
    """(3, 3) float64: the intrinsics after `window` = (x0, y0, w, h) pixels is cut out and resized to
    `size` = (out_w, out_h): ``u' = (u + 0.5 - x0) * sx - 0.5`` with ``sx = out_w / w`` (and likewise in v)."""
    x0, y0, w, h = (float(v) for v in window)
    sx, sy = int(size[0]) / w, int(size[1]) / h
    K = np.asarray(K, np.float64)
    return np.array(
        [
            [K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5 - x0) * sx - 0.5],
            [0.0, K[1, 1] * sy, (K[1, 2] + 0.5 - y0) * sy - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )


def crop_and_resize(
    sample: ArraySample, window: tuple[float, float, float, float], size: tuple[int, int]
) -> ArraySample:
    """Crop `window` = (x0, y0, w, h) pixels (may be fractional) out of the image and resize to `size`.

    Pixel centres are integers (docs/architecture.md, "Conventions"), so the continuous image spans [-0.5, W - 0.5); the
    window's left edge is at x0 - 0.5. The new intrinsics are exact (`window_intrinsics`).

    Args:
        sample: the decoded sample (image (H, W, 3) uint8, K (3, 3)); its instances are kept,
            its masks dropped (they would need the same warp; the trainer does not use them).
        window: (x0, y0, w, h) in pixels of the source image.
        size: (out_w, out_h).

    Returns:
        A new sample with the warped image, the updated K and K_source (the stored image's K).
    """
    x0, y0, w, h = (float(v) for v in window)
    out_w, out_h = int(size[0]), int(size[1])
    if w <= 0 or h <= 0 or out_w <= 0 or out_h <= 0:
        raise ValueError(f"crop window {window} and size {size} must be positive")
    sx, sy = out_w / w, out_h / h
    # Affine map source pixel centre -> output pixel centre; cv2.warpAffine uses the same convention.
    A = np.array([[sx, 0.0, (0.5 - x0) * sx - 0.5], [0.0, sy, (0.5 - y0) * sy - 0.5]])
    image = sample.image
    if w == image.shape[1] and h == image.shape[0] and x0 == 0 and y0 == 0:
        interp = cv2.INTER_AREA if sx < 1 or sy < 1 else cv2.INTER_LINEAR
        warped = cv2.resize(image, (out_w, out_h), interpolation=interp)
    else:
        if sx < 1 or sy < 1:  # pre-shrink so the affine sampling does not alias
            pre = cv2.resize(image, None, fx=min(1.0, sx * 1.5), fy=min(1.0, sy * 1.5), interpolation=cv2.INTER_AREA)
            fx, fy = pre.shape[1] / image.shape[1], pre.shape[0] / image.shape[0]
            P = np.array([[fx, 0, 0.5 * fx - 0.5], [0, fy, 0.5 * fy - 0.5], [0, 0, 1]])
            A_full = np.vstack([A, [0, 0, 1]]) @ np.linalg.inv(P)
            warped = cv2.warpAffine(
                pre, A_full[:2], (out_w, out_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
            )
        else:
            warped = cv2.warpAffine(image, A, (out_w, out_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    K = np.asarray(sample.K, np.float64)
    return dataclasses.replace(
        sample,
        image=np.ascontiguousarray(warped),
        K=window_intrinsics(K, window, size),
        masks=None,
        masks_visib=None,
        K_source=K if sample.K_source is None else sample.K_source,  # metrics in the stored image's pixels use this
    )


def resize_to_input(sample: ArraySample, size: int) -> ArraySample:
    """The whole image resized to size x size (aspect ratio not kept, as in the method), K updated."""
    h, w = sample.image.shape[:2]
    return crop_and_resize(sample, (0.0, 0.0, float(w), float(h)), (size, size))


def resize_batch_to_input(images: Any, K: Any, size: int) -> tuple[Any, Any]:
    """`resize_to_input` for a torch batch: (B, 3, H, W) images and (B, 3, 3) K -> size x size and the new K.

    Bilinear with antialiasing (torch), where the loaders use OpenCV's area filter: the pixels differ
    slightly, the intrinsics are the same exact map (`crop_and_resize` with the whole image as window).
    For a method that reads images as stored and feeds a resized copy to a network (train e2e).
    """
    import torch
    import torch.nn.functional as F

    h, w = images.shape[-2:]
    small = F.interpolate(images, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    sx, sy = size / w, size / h
    A = torch.tensor([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]], dtype=K.dtype)
    return small, A.to(K.device) @ K


class InputResize:
    """`resize_to_input` as a ShardStream transform ``f(sample, rng)`` (picklable, for DataLoader workers).

    Args:
        size: the network input side in pixels (square).
    """

    def __init__(self, size: int):
        self.size = int(size)

    def __call__(self, sample: ArraySample, rng: np.random.Generator | None = None) -> ArraySample:
        return resize_to_input(sample, self.size)


@dataclass(frozen=True)
class AugmentParams:
    """One draw of `OnlineAugment`: crop window (x0, y0, w, h) px and colour factors."""

    window: tuple[float, float, float, float]
    brightness: float
    contrast: float
    saturation: float
    hue_shift: float  # fraction of a full turn


class OnlineAugment:
    """Random crop-zoom-shift and colour jitter, pose-exact (module docstring), then the input resize.

    Args:
        size: the network input (square).
        zoom: (min, max) side of the crop window as a fraction of the image (1 = no zoom).
        shift: maximum shift of the window centre, fraction of the image side.
        brightness, contrast, saturation: (min, max) multiplicative factors.
        hue: maximum hue shift, fraction of a full turn.
        tries: crop draws before falling back to the whole image when objects would leave the view.
    """

    def __init__(
        self,
        size: int,
        zoom: tuple[float, float] = (0.75, 1.0),
        shift: float = 0.1,
        brightness: tuple[float, float] = (0.75, 1.25),
        contrast: tuple[float, float] = (0.75, 1.25),
        saturation: tuple[float, float] = (0.7, 1.3),
        hue: float = 0.03,
        tries: int = 10,
    ):
        if not 0 < zoom[0] <= zoom[1] <= 1:
            raise ValueError(f"zoom must satisfy 0 < min <= max <= 1, got {zoom}")
        self.size, self.zoom, self.shift = int(size), zoom, float(shift)
        self.brightness, self.contrast, self.saturation, self.hue = brightness, contrast, saturation, float(hue)
        self.tries = int(tries)

    def draw(self, sample: ArraySample, rng: np.random.Generator) -> AugmentParams:
        """Random parameters for this sample; the window keeps every object centre inside it."""
        h, w = sample.image.shape[:2]
        centres = object_centres_px(sample.K, sample.poses)
        window = (0.0, 0.0, float(w), float(h))
        for _ in range(self.tries):
            s = rng.uniform(*self.zoom)
            cw, ch = s * w, s * h
            cx = (w - cw) / 2 + rng.uniform(-self.shift, self.shift) * w
            cy = (h - ch) / 2 + rng.uniform(-self.shift, self.shift) * h
            x0, y0 = float(np.clip(cx, 0, w - cw)), float(np.clip(cy, 0, h - ch))
            inside = (
                (centres[:, 0] >= x0 - 0.5)
                & (centres[:, 0] < x0 + cw - 0.5)
                & (centres[:, 1] >= y0 - 0.5)
                & (centres[:, 1] < y0 + ch - 0.5)
            )
            if inside.all():
                window = (x0, y0, float(cw), float(ch))
                break
        return AugmentParams(
            window=window,
            brightness=float(rng.uniform(*self.brightness)),
            contrast=float(rng.uniform(*self.contrast)),
            saturation=float(rng.uniform(*self.saturation)),
            hue_shift=float(rng.uniform(-self.hue, self.hue)),
        )

    def apply(self, sample: ArraySample, params: AugmentParams) -> ArraySample:
        """Apply drawn parameters: crop + resize (K updated), then colour; deterministic."""
        out = crop_and_resize(sample, params.window, (self.size, self.size))
        img = out.image.astype(np.float32)
        mean = img.mean()
        img = (img - mean) * params.contrast + mean * params.brightness
        img = np.clip(img, 0, 255).astype(np.uint8)
        if params.saturation != 1.0 or params.hue_shift != 0.0:
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL).astype(np.float32)
            hsv[..., 0] = (hsv[..., 0] + params.hue_shift * 256.0) % 256.0
            hsv[..., 1] = np.clip(hsv[..., 1] * params.saturation, 0, 255)
            img = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB_FULL)
        return dataclasses.replace(out, image=img)

    def __call__(self, sample: ArraySample, rng: np.random.Generator) -> ArraySample:
        return self.apply(sample, self.draw(sample, rng))
