"""Mask and box arithmetic that the checks of own and of foreign samples share."""

from __future__ import annotations

import numpy as np

__all__ = ["NO_BOX", "iou"]

NO_BOX = (-1, -1, -1, -1)  # BOP's bbox_obj and bbox_visib of an instance with px_count_visib 0


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (h, w) bool masks; 1.0 when both are empty."""
    union = int((a | b).sum())
    return int((a & b).sum()) / union if union else 1.0
