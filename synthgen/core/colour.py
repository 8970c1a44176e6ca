"""Colour: the one sRGB transfer function (IEC 61966-2-1), both ways, and the one HSV jitter.

Renderers work in linear light; a sample is encoded to sRGB once, at the end.

HSV (`adjust_hsv`, `hsv_to_rgb`) always acts on sRGB-encoded values in [0, 1] and its
parameters mean one thing everywhere (material jitter, the 2D hue augmentation,
procedural background colours):
    hue shift:        added to the hue, in turns (1.0 = a full circle; wraps);
    saturation scale: multiplies the HSV saturation S = (max - min) / max, clipped to [0, 1];
    value scale:      multiplies the HSV value V = max, clipped to [0, 1].
The 2D augmentation's `saturation` is a different operation (a blend towards the
pixel's luma, synthgen.finish.composite.augment_colour) and is called a luma blend there.
Blender applies the same jitter with its Hue/Saturation/Value node; how the parameters
map onto that node, and where its math differs, is in synthgen.render.blender.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "adjust_hsv",
    "hsv_to_rgb",
    "linear_to_srgb",
    "linear_to_srgb_u8",
    "quantise",
    "spread_channels",
    "srgb_to_linear",
]


def srgb_to_linear(srgb: np.ndarray) -> np.ndarray:
    """sRGB-encoded values -> linear light (IEC 61966-2-1), float32.

    Args:
        srgb: uint8 (0..255) or float in [0, 1], any shape.

    Returns:
        float32 array of the same shape, linear light in [0, 1].
    """
    srgb = np.asarray(srgb)
    if srgb.dtype == np.uint8:
        if srgb.ndim == 3 and srgb.shape[2] in (1, 3, 4):  # an image: OpenCV's LUT, 4x faster than indexing
            return cv2.LUT(np.ascontiguousarray(srgb), _SRGB_U8_TO_LINEAR_COLUMN).reshape(srgb.shape)
        return _SRGB_U8_TO_LINEAR[srgb]
    s = srgb.astype(np.float32)
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4).astype(np.float32)


_SRGB_U8_TO_LINEAR = srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)
_SRGB_U8_TO_LINEAR_COLUMN = np.ascontiguousarray(_SRGB_U8_TO_LINEAR.reshape(256, 1))


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear light -> sRGB-encoded float32 in [0, 1] (clipped first; no quantisation)."""
    x = np.clip(np.asarray(linear, dtype=np.float32), 0.0, 1.0)
    if x.ndim == 0:
        x = x.reshape(1)
    flat = np.ascontiguousarray(x).reshape(-1, 1)
    # cv2.pow is SIMD: twice as fast as numpy's pow on a 640x480 image, same to 4e-7.
    out = cv2.pow(flat, 1 / 2.4)
    out *= np.float32(1.055)
    out -= np.float32(0.055)
    low = flat <= 0.0031308
    out[low] = flat[low] * np.float32(12.92)
    return out.reshape(np.shape(linear)).astype(np.float32, copy=False)


def linear_to_srgb_u8(linear: np.ndarray) -> np.ndarray:
    """Linear light -> sRGB uint8: clip to [0, 1], encode, round to nearest."""
    return quantise(linear_to_srgb(linear))


def quantise(srgb: np.ndarray) -> np.ndarray:
    """sRGB floats in [0, 1] -> uint8: scale by 255, round to nearest (ties to even), clip.

    float32 arrays take one OpenCV pass after the clip (its saturating conversion rounds
    as np.rint does, on the same float32 product): the same bytes as the numpy route,
    which other dtypes take.
    """
    srgb = np.asarray(srgb)
    if srgb.dtype != np.float32 or srgb.size == 0:
        return np.clip(np.rint(srgb * 255.0), 0, 255).astype(np.uint8)
    clipped = np.clip(srgb, np.float32(0.0), np.float32(1.0))
    return cv2.convertScaleAbs(clipped.reshape(-1, 1), alpha=255.0).reshape(srgb.shape)


def spread_channels(plane: np.ndarray) -> np.ndarray:
    """(H, W) -> (H, W, 3) float32, the value repeated in each channel (one OpenCV merge).

    For per-pixel factors on an image: `image *= spread_channels(w)` gives image * w[..., None]
    bit for bit, several times faster, as numpy's broadcasting over a last axis of 3 runs
    its inner loop three elements at a time.
    """
    plane = np.ascontiguousarray(plane, dtype=np.float32)
    if plane.ndim != 2:
        raise ValueError(f"plane must be (H, W), got {plane.shape}")
    return cv2.merge([plane, plane, plane])


def _as_image(values: np.ndarray) -> np.ndarray:
    """(..., 3) -> a contiguous float32 (rows, cols, 3) image OpenCV converts in one call."""
    v = np.ascontiguousarray(values, dtype=np.float32)
    return v.reshape(_image_shape(v.shape))


def _image_shape(shape: tuple[int, ...]) -> tuple[int, int, int]:
    """An (H, W, 3) shape as it is; any other (..., 3) as one row (1, n, 3)."""
    if len(shape) == 3:
        return shape  # type: ignore[return-value]
    return (1, int(np.prod(shape[:-1], dtype=np.int64)), 3)


def hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    """HSV -> sRGB-encoded RGB (OpenCV's float conversion).

    Args:
        hsv: (..., 3) float: hue in turns (any real; taken modulo 1), saturation and value
            in [0, 1]. The hue is turned into degrees in the input's own precision, then
            everything is converted to float32.

    Returns:
        (..., 3) float32 RGB in [0, 1].
    """
    hsv = np.asarray(hsv)
    if hsv.shape[-1:] != (3,):
        raise ValueError(f"hsv must have shape (..., 3), got {hsv.shape}")
    degrees = np.stack([hsv[..., 0] % 1.0 * 360.0, hsv[..., 1], hsv[..., 2]], axis=-1).astype(np.float32)
    out = cv2.cvtColor(degrees.reshape(_image_shape(degrees.shape)), cv2.COLOR_HSV2RGB)
    return out.reshape(hsv.shape)


def adjust_hsv(
    rgb: np.ndarray, hue_shift: float = 0.0, saturation_scale: float = 1.0, value_scale: float = 1.0
) -> np.ndarray:
    """The one HSV jitter of sRGB-encoded colours (see the module docstring for the meanings).

    Converts with OpenCV's float32 RGB <-> HSV (hue in degrees inside), shifts the hue by
    360 * (hue_shift mod 1) degrees, scales S and V and clips them to [0, 1], converts
    back and clips to [0, 1]. A parameter at its identity value (hue_shift an integer,
    a scale of 1) is skipped; with all three at identity the input comes back (as
    float32, clipped to [0, 1]) without a conversion.

    Args:
        rgb: (..., 3) sRGB-encoded colours in [0, 1] (float; uint8 is not accepted).
        hue_shift: turns added to the hue.
        saturation_scale: factor on the HSV saturation (0 = grey).
        value_scale: factor on the HSV value (brightness of the largest channel).

    Returns:
        (..., 3) float32 in [0, 1].
    """
    rgb = np.asarray(rgb)
    if rgb.shape[-1:] != (3,) or rgb.dtype == np.uint8:
        raise ValueError(f"rgb must be float (..., 3) in [0, 1], got {rgb.dtype} {rgb.shape}")
    shift = hue_shift % 1.0
    if shift == 0.0 and saturation_scale == 1.0 and value_scale == 1.0:
        return np.clip(rgb.astype(np.float32), 0.0, 1.0)
    hsv = cv2.cvtColor(_as_image(rgb), cv2.COLOR_RGB2HSV)  # H in degrees [0, 360), S, V in [0, 1]
    if shift:
        # h + shift lies in [0, 720): one subtraction of 360 is exactly the float32 remainder
        # (Sterbenz), in place and without numpy's slower fmod.
        hue = hsv[..., 0]
        hue += np.float32(360.0 * shift)
        hue[hue >= np.float32(360.0)] -= np.float32(360.0)
    if saturation_scale != 1.0:
        hsv[..., 1] = np.clip(hsv[..., 1] * np.float32(saturation_scale), 0.0, 1.0)
    if value_scale != 1.0:
        hsv[..., 2] = np.clip(hsv[..., 2] * np.float32(value_scale), 0.0, 1.0)
    return np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0.0, 1.0).reshape(rgb.shape)
