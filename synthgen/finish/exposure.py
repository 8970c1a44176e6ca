"""Exposure of the rendered objects: auto-exposure with highlight protection, per image.

A renderer returns linear light whose scale follows the scene's light powers; a camera
picks its exposure so that the subject sits mid-scale without burning its highlights.
This module does that for the render layer alone (the photographic background was
exposed by its own camera), in linear light, after the warp and before compositing
(docs/exposure.md). With v = max(r, g, b) / alpha, the unpremultiplied max-channel value
of a pixel, over each instance's metered pixels (instance id k, alpha >= METER_MIN_ALPHA):

    m     = median over instances of (median of v over the instance)       (linear)
    h     = max over instances of (the highlight_percentile-th percentile of v)
    T     = srgb_to_linear(target_brightness / 255),  L = srgb_to_linear(highlight_level / 255)
    g0    = T / m * 2**offset_stops                                        (the target)
    gain  = max(min(g0, L / h), g0 / 2**highlight_max_stops), within 2**[-MAX_GAIN_STOPS, MAX_GAIN_STOPS]
    rgb'  = gain * rgb                      (then, with a knee, alpha * shoulder(rgb' / alpha))

Every instance counts once in m, so a large dark object does not set the exposure for a
small bright one; the highlight term keeps every instance's brightest pixels (all but
100 - highlight_percentile %) at or below L, so little of any object clips to white.
An image whose objects span more than the range from T to L is exposed for its
highlights and comes out darker than the target, as a camera's highlight-weighted meter
would, but by at most highlight_max_stops: a glint on one object does not black out the
others (measured on scenes/animal_toys.yaml: without the bound the darkest tenth of the
instances fell from median 69 to 57; docs/exposure.md). Since max-channel, medians and
percentiles commute with a positive scale, the metered median lands on T * 2**offset
exactly when the highlights allow.

shoulder(x) = x up to the knee k, above it k + (1 - k)(1 - exp(-(x - k) / (1 - k))): the
identity's value and slope at k, approaching 1 without reaching it (a film-like
response; off by default, as the highlight term already keeps the objects below white).
One gain for all pixels of the render equals choosing the light power (and the ambient)
per image: the same scene under another exposure.

The exposure touches rgb only: alpha, instance ids and depth, hence every annotation,
are unchanged. `object_brightness` is the measure the exposure is judged by (the stats
panel of synthgen.inspect.stats): per instance, in the stored 8-bit image, within the
visible mask, the median max-channel value and the share of pixels at >= CLIP_LEVEL.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from synthgen.core.colour import srgb_to_linear
from synthgen.scene.spec import ExposureSpec, RenderResult

__all__ = [
    "CLIP_LEVEL",
    "EXPOSURE_MODES",
    "MAX_GAIN_STOPS",
    "METER_MIN_ALPHA",
    "Metering",
    "expose_render",
    "exposure_gain",
    "highlight_shoulder",
    "meter_objects",
    "object_brightness",
]

EXPOSURE_MODES = ("auto", "off")
METER_MIN_ALPHA = 0.5  # edge pixels with less coverage are mostly background: not metered
MAX_GAIN_STOPS = 10.0  # a black or blinding render is not scaled beyond 2**+-10
CLIP_LEVEL = 250  # 8-bit max-channel value counted as clipped by object_brightness


@dataclass(frozen=True)
class Metering:
    """What the meter read from a render (linear, unpremultiplied max-channel values).

    Attributes:
        median: median over instances of each instance's median; None: nothing metered.
        highlight: max over instances of each instance's highlight percentile; None when
            nothing was metered or no percentile was asked for.
        instances: instances with at least one metered pixel.
    """

    median: float | None
    highlight: float | None
    instances: int


def _linear(code_value: float) -> float:
    """An 8-bit sRGB code value (0-255, fractional allowed) in linear light."""
    return float(srgb_to_linear(np.float32(code_value / 255.0)))


def meter_objects(
    rgb: np.ndarray, alpha: np.ndarray, instance_ids: np.ndarray, highlight_percentile: float | None = None
) -> Metering:
    """Meter the rendered objects, each instance once (module docstring).

    Args:
        rgb: (H, W, 3) float linear light, premultiplied by alpha.
        alpha: (H, W) float coverage in [0, 1].
        instance_ids: (H, W) int, 0 = background.
        highlight_percentile: in [0, 100], or None for no highlight reading.

    Returns:
        Metering over pixels with instance_ids > 0 and alpha >= METER_MIN_ALPHA.

    Raises:
        ValueError: shapes that disagree.
    """
    rgb, alpha = np.asarray(rgb, dtype=np.float32), np.asarray(alpha, dtype=np.float32)
    ids = np.asarray(instance_ids)
    if rgb.shape != (*alpha.shape, 3) or ids.shape != alpha.shape:
        raise ValueError(f"rgb {rgb.shape}, alpha {alpha.shape}, instance_ids {ids.shape}: expected (H, W, 3), (H, W)")
    metered = (ids > 0) & (alpha >= METER_MIN_ALPHA)
    if not metered.any():
        return Metering(None, None, 0)
    # The brightest channel per pixel, reduced channel by channel (numpy's max over a last
    # axis of 3 runs three elements at a time: 6x slower), then divided out of the coverage.
    value = np.maximum(np.maximum(rgb[..., 0], rgb[..., 1]), rgb[..., 2])[metered] / alpha[metered]
    owner = ids[metered]
    medians, highs = [], []
    for k in np.unique(owner):
        v = value[owner == k]
        medians.append(float(np.median(v)))
        if highlight_percentile is not None:
            highs.append(float(np.percentile(v, highlight_percentile)))
    return Metering(float(np.median(medians)), max(highs) if highs else None, len(medians))


def exposure_gain(metering: Metering, exposure: ExposureSpec) -> float:
    """The linear gain of an image: max(min(g0, L / h), g0 / 2**highlight_max_stops) (module docstring).

    Args:
        metering: meter_objects' reading. Nothing metered: 2**offset_stops alone; a zero
            reading is ignored (its term would be infinite).
        exposure: mode "auto" ("off" gives 1.0), target_brightness, offset_stops,
            highlight_level, highlight_max_stops.

    Returns:
        gain > 0, within 2**[-MAX_GAIN_STOPS, MAX_GAIN_STOPS].

    Raises:
        ValueError: an unknown mode.
    """
    if exposure.mode not in EXPOSURE_MODES:
        raise ValueError(f"exposure.mode: {exposure.mode!r} (expected one of {', '.join(EXPOSURE_MODES)})")
    if exposure.mode == "off":
        return 1.0
    stops = float(exposure.offset_stops)
    if metering.median is not None and metering.median > 0:
        stops += float(np.log2(_linear(exposure.target_brightness) / metering.median))
    if metering.highlight is not None and metering.highlight > 0:
        protected = float(np.log2(_linear(exposure.highlight_level) / metering.highlight))
        stops = max(min(stops, protected), stops - float(exposure.highlight_max_stops))
    return float(2.0 ** np.clip(stops, -MAX_GAIN_STOPS, MAX_GAIN_STOPS))


def highlight_shoulder(x: np.ndarray, knee: float | None) -> np.ndarray:
    """Compress linear values above `knee` smoothly towards 1 (module docstring); float32.

    Args:
        x: linear light, any shape, >= 0.
        knee: in (0, 1); None returns x unchanged.

    Raises:
        ValueError: a knee outside (0, 1).
    """
    x = np.asarray(x, dtype=np.float32)
    if knee is None:
        return x
    if not 0.0 < knee < 1.0:
        raise ValueError(f"shoulder knee {knee!r} (expected 0 < knee < 1, linear)")
    k, span = np.float32(knee), np.float32(1.0 - knee)
    above = x > k
    out = x.copy()
    out[above] = k + span * -np.expm1(-(x[above] - k) / span)
    return out


def expose_render(result: RenderResult, exposure: ExposureSpec) -> tuple[RenderResult, dict[str, Any]]:
    """The render with its objects exposed as `exposure` says; everything but rgb unchanged.

    Args:
        result: a RenderResult (rgb premultiplied linear light).
        exposure: the image's ExposureSpec.

    Returns:
        (exposed, info): a RenderResult sharing alpha, instance_ids and depth with
        `result` (`result` itself for mode "off"), and the record of what was done:
        {"mode", "target_brightness", "offset_stops", "highlight_percentile",
        "highlight_level", "highlight_max_stops", "shoulder_knee", "metered_median", "metered_highlight" (linear,
        None when not metered), "gain", "highlight_limited" (the highlight term set the gain)}.

    Raises:
        ValueError: an unknown mode or a bad knee.
    """
    info: dict[str, Any] = {
        "mode": exposure.mode,
        "target_brightness": float(exposure.target_brightness),
        "offset_stops": float(exposure.offset_stops),
        "highlight_percentile": exposure.highlight_percentile,
        "highlight_level": float(exposure.highlight_level),
        "highlight_max_stops": float(exposure.highlight_max_stops),
        "shoulder_knee": exposure.shoulder_knee,
        "metered_median": None,
        "metered_highlight": None,
        "gain": 1.0,
        "highlight_limited": False,
    }
    if exposure.mode == "off":
        exposure_gain(Metering(None, None, 0), exposure)  # validates the mode
        return result, info
    metering = meter_objects(result.rgb, result.alpha, result.instance_ids, exposure.highlight_percentile)
    gain = exposure_gain(metering, exposure)
    unprotected = exposure_gain(replace(metering, highlight=None), exposure)
    rgb = np.asarray(result.rgb, dtype=np.float32) * np.float32(gain)
    if exposure.shoulder_knee is not None:
        alpha = np.asarray(result.alpha, dtype=np.float32)[..., None]
        covered = np.broadcast_to(alpha > 0, rgb.shape)
        colour = np.zeros_like(rgb)
        np.divide(rgb, alpha, out=colour, where=covered)
        rgb = np.where(covered, highlight_shoulder(colour, exposure.shoulder_knee) * alpha, 0.0)
    info.update(
        metered_median=metering.median,
        metered_highlight=metering.highlight,
        gain=gain,
        highlight_limited=bool(gain < unprotected),
    )
    exposed = replace(result, rgb=np.ascontiguousarray(rgb, dtype=np.float32), info=dict(result.info))
    return exposed, info


def object_brightness(image: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """How bright an instance is in a stored image: the measure of the exposure model.

    Args:
        image: (H, W, 3) uint8 sRGB, the image as stored.
        mask: (H, W) bool, the instance's visible pixels (BOP mask_visib).

    Returns:
        (median, clipped): the median over the mask of max(r, g, b) (0-255), and the
        share of those pixels with max(r, g, b) >= CLIP_LEVEL (0-1); (nan, nan) for an
        empty mask.

    Raises:
        ValueError: shapes that disagree.
    """
    image, mask = np.asarray(image), np.asarray(mask, dtype=bool)
    if image.ndim != 3 or image.shape[2] != 3 or mask.shape != image.shape[:2]:
        raise ValueError(f"image {image.shape}, mask {mask.shape}: expected (H, W, 3) and (H, W)")
    if not mask.any():
        return float("nan"), float("nan")
    peak = image[mask].max(axis=1)
    return float(np.median(peak)), float(np.mean(peak >= CLIP_LEVEL))
