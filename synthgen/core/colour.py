"""Colour: the one sRGB transfer function (IEC 61966-2-1), both ways.

Renderers work in linear light; a sample is encoded to sRGB once, at the end.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["linear_to_srgb", "linear_to_srgb_u8", "quantise", "srgb_to_linear"]


def srgb_to_linear(srgb: np.ndarray) -> np.ndarray:
    """sRGB-encoded values -> linear light (IEC 61966-2-1), float32.

    Args:
        srgb: uint8 (0..255) or float in [0, 1], any shape.

    Returns:
        float32 array of the same shape, linear light in [0, 1].
    """
    srgb = np.asarray(srgb)
    if srgb.dtype == np.uint8:
        return _SRGB_U8_TO_LINEAR[srgb]
    s = srgb.astype(np.float32)
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4).astype(np.float32)


_SRGB_U8_TO_LINEAR = srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)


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
    return np.clip(np.rint(srgb * 255.0), 0, 255).astype(np.uint8)
