"""Matching detections to ground-truth instances: the evaluation's rule, also used by e2e training.

Each ground-truth instance is matched to at most one detection of its own class, greedily by
increasing distance between the projected centres (in the pixels of the K given), each detection
used once; an instance left without one is undetected (train.evaluation.evaluate counts it as a failure).

Detection rates (`detected_flags`, the report's detected_pct and detected_any_class_pct): an instance
counts as detected when its matched detection's projected centre lies within its apparent radius of
its own projected centre: distance <= r = 0.5 * sqrt(fx * fy) * diameter / t_z pixels (half the
projected model diameter, K's pixels, t_z the instance's true depth; `apparent_radius_px`). A match
farther away stays the instance's match (its pose errors are computed as usual) but is not counted
as a detection of it. "Detected, any class" applies the same gate to the same greedy nearest-centre
matching run with the classes ignored; an instance can be detected by its own class and not by any
class (its own-class detection went to a nearer instance of another class): neither flag implies
the other.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from synthgen.core.geometry import project_points
from train.method import Detection

__all__ = [
    "apparent_radius_px",
    "detected_flags",
    "match_detections",
    "matched_estimates",
    "within_radius",
]


def _centre(K: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(2,) pixel projection of the model origin at t (metres)."""
    return project_points(np.asarray(t, np.float64)[None], K)[0]


def _greedy_match(
    gt_classes: Sequence[int] | None, gt_t: Sequence[np.ndarray], detections: Sequence[Detection], K: np.ndarray
) -> list[int | None]:
    """The module's greedy nearest-centre matching; `gt_classes` None: a detection of any class may match."""
    pairs = []
    for i, t in enumerate(gt_t):
        c = _centre(K, t)
        for j, det in enumerate(detections):
            if gt_classes is None or det.class_index == gt_classes[i]:
                pairs.append((float(np.linalg.norm(_centre(K, det.t.double().cpu().numpy()) - c)), i, j))
    match: list[int | None] = [None] * len(gt_t)
    used: set[int] = set()
    for _, i, j in sorted(pairs):
        if match[i] is None and j not in used:
            match[i], used = j, used | {j}
    return match


def match_detections(
    gt_classes: Sequence[int], gt_t: Sequence[np.ndarray], detections: Sequence[Detection], K: np.ndarray
) -> list[int | None]:
    """For each ground-truth instance, the index of its detection in `detections` or None (module docstring)."""
    if len(gt_classes) != len(gt_t):
        raise ValueError(f"match_detections: {len(gt_classes)} classes for {len(gt_t)} translations")
    return _greedy_match(gt_classes, gt_t, detections, K)


def apparent_radius_px(K: np.ndarray, t: np.ndarray, diameter: float) -> float:
    """Half the projected model diameter, 0.5 * sqrt(fx * fy) * diameter / t_z, in K's pixels.

    Args:
        K: (3, 3) intrinsics. t: (3,) the instance's translation, metres (t_z > 0).
        diameter: the model's diameter, metres.

    Raises:
        ValueError: t_z <= 0 (no apparent size behind the camera).
    """
    K, t = np.asarray(K, np.float64), np.asarray(t, np.float64)
    if not t[2] > 0:
        raise ValueError(f"apparent_radius_px: t_z must be > 0, got {t[2]}")
    return 0.5 * math.sqrt(K[0, 0] * K[1, 1]) * float(diameter) / float(t[2])


def within_radius(K: np.ndarray, t_gt: np.ndarray, t_det: np.ndarray, diameter: float) -> bool:
    """Whether t_det's projected centre lies within the instance's apparent radius of t_gt's (distance <= r).

    Args:
        K: (3, 3) intrinsics of the image the detections are in (the network input's).
        t_gt: (3,) the instance's true translation, metres. t_det: (3,) the detection's, metres.
        diameter: the instance's model diameter, metres; r = `apparent_radius_px`(K, t_gt, diameter).
    """
    distance = float(np.linalg.norm(_centre(K, t_det) - _centre(K, t_gt)))
    return distance <= apparent_radius_px(K, t_gt, diameter)


def detected_flags(
    gt_classes: Sequence[int],
    gt_t: Sequence[np.ndarray],
    diameters: Sequence[float],
    detections: Sequence[Detection],
    K: np.ndarray,
) -> tuple[list[bool], list[bool]]:
    """(detected, detected_any_class) per ground-truth instance (module docstring: the radius rule).

    Args:
        gt_classes: class index per instance. gt_t: (3,) translation per instance, metres.
        diameters: model diameter per instance, metres.
        detections: the image's detections (pose t in metres, the camera of K).
        K: (3, 3) intrinsics the detections are matched in (the network input's).

    Returns:
        detected[i]: `match_detections` gave instance i a detection (of its class) within its radius;
        detected_any_class[i]: the matching with the classes ignored gave it one within its radius.

    Raises:
        ValueError: lists of different lengths, or an instance at t_z <= 0 that has a match.
    """
    if not len(gt_classes) == len(gt_t) == len(diameters):
        raise ValueError(f"detected_flags: {len(gt_classes)} classes, {len(gt_t)} translations, "
                         f"{len(diameters)} diameters")  # fmt: skip

    def gated(match: list[int | None]) -> list[bool]:
        return [j is not None and within_radius(K, t, detections[j].t.double().cpu().numpy(), d)
                for j, t, d in zip(match, gt_t, diameters, strict=True)]  # fmt: skip

    return gated(match_detections(gt_classes, gt_t, detections, K)), gated(_greedy_match(None, gt_t, detections, K))


def matched_estimates(
    gt_classes: Sequence[int], gt_t: Sequence[np.ndarray], detections: Sequence[Detection], K: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Each instance's matched pose (R, t) as float64 numpy (`match_detections`), None when undetected."""
    match = match_detections(gt_classes, gt_t, detections, K)
    return [None if j is None else (detections[j].R.double().numpy(), detections[j].t.double().numpy()) for j in match]
