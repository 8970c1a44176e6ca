"""How far another renderer's masks, counts and boxes may be from our silhouette.

The derivation and the measurements behind each number are in synthgen.inspect.qa's
module docstring ("The tolerance"); the checks of foreign samples (checks.foreign_sample)
apply them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from synthgen.inspect.checks.pixels import NO_BOX

__all__ = [
    "FOREIGN_BBOX_TOL_PX",
    "FOREIGN_COUNT_EDGE_FRACTION",
    "FOREIGN_COUNT_REL_TOL",
    "FOREIGN_MASK_MIN_IOU",
    "bop_box",
    "boxes_near",
    "count_tolerance",
    "edge_band",
]

FOREIGN_MASK_MIN_IOU = 0.9
FOREIGN_COUNT_REL_TOL = 0.02
FOREIGN_BBOX_TOL_PX = 2
FOREIGN_COUNT_EDGE_FRACTION = 0.5


def edge_band(mask: np.ndarray, border_is_edge: bool) -> np.ndarray:
    """Pixels with an 8-neighbour of the other value: the 1-px band on both sides of the mask's edge.

    Args:
        mask: (h, w) bool.
        border_is_edge: pad with False (a silhouette on its own canvas) rather than by
            replicating the border (a mask clipped to the image, whose border is no edge).

    Returns:
        (h, w) bool.
    """
    band = np.zeros_like(mask)
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return band
    cols = np.flatnonzero(mask.any(axis=0))
    # Only pixels within 1 px of a set pixel can be in the band: work on that window (a 640 x 480
    # image holds an object of a few thousand pixels), whose margin rows and columns are unset
    # unless they are the array's own border, so padding the window pads as the whole would.
    r0, r1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, mask.shape[0])
    c0, c1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, mask.shape[1])
    band[r0:r1, c0:c1] = _window_band(mask[r0:r1, c0:c1], border_is_edge)
    return band


def _window_band(mask: np.ndarray, border_is_edge: bool) -> np.ndarray:
    p = np.pad(mask, 1, mode="constant") if border_is_edge else np.pad(mask, 1, mode="edge")
    h, w = mask.shape
    any_in = np.zeros_like(mask)
    any_out = np.zeros_like(mask)
    for dy in range(3):
        for dx in range(3):
            s = p[dy : dy + h, dx : dx + w]
            any_in |= s
            any_out |= ~s
    return any_in & any_out


def count_tolerance(mask: np.ndarray, border_is_edge: bool) -> float:
    """How far another renderer's pixel count of this mask may be from it: max(FOREIGN_COUNT_REL_TOL
    of the count, FOREIGN_COUNT_EDGE_FRACTION x its perimeter pixels), in pixels.

    Args:
        mask: (h, w) bool.
        border_is_edge: as for `edge_band`.
    """
    perimeter = int((edge_band(mask, border_is_edge=border_is_edge) & mask).sum())
    return max(FOREIGN_COUNT_REL_TOL * int(mask.sum()), FOREIGN_COUNT_EDGE_FRACTION * perimeter)


def bop_box(box: tuple[int, int, int, int]) -> list[int]:
    """synthgen's (x, y, w, h) with w = x_max - x_min + 1 in bop_toolkit calc_2d_bbox's w = x_max - x_min."""
    x, y, w, h = box
    return list(NO_BOX) if w < 0 else [x, y, w - 1, h - 1]


def boxes_near(box: Any, want: list[int], xy_tol: float, wh_tol: float) -> bool:
    """A stored (x, y, w, h) is 4 numbers within xy_tol of want's x, y and wh_tol of its w, h (pixels)."""
    if not (isinstance(box, list) and len(box) == 4 and all(isinstance(v, int | float) for v in box)):
        return False
    tols = (xy_tol, xy_tol, wh_tol, wh_tol)
    return all(abs(v - w) <= tol for v, w, tol in zip(box, want, tols, strict=True))
