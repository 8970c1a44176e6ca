"""Matching detections to ground-truth instances: the evaluation's rule, also used by e2e training.

Each ground-truth instance is matched to at most one detection of its own class, greedily by
increasing distance between the projected centres (in the pixels of the K given), each detection
used once; an instance left without one is undetected (train.evaluate counts it as a failure).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from synthgen.core.geometry import project_points
from train.decode import Detection

__all__ = ["batch_instances", "match_detections", "matched_estimates"]


def _centre(K: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(2,) pixel projection of the model origin at t (metres)."""
    return project_points(np.asarray(t, np.float64)[None], K)[0]


def match_detections(
    gt_classes: Sequence[int], gt_t: Sequence[np.ndarray], detections: Sequence[Detection], K: np.ndarray
) -> list[int | None]:
    """For each ground-truth instance, the index of its detection in `detections` or None (module docstring)."""
    pairs = []
    for i, (k, t) in enumerate(zip(gt_classes, gt_t, strict=True)):
        c = _centre(K, t)
        for j, det in enumerate(detections):
            if det.class_index == k:
                pairs.append((float(np.linalg.norm(_centre(K, det.t.double().cpu().numpy()) - c)), i, j))
    match: list[int | None] = [None] * len(gt_classes)
    used: set[int] = set()
    for _, i, j in sorted(pairs):
        if match[i] is None and j not in used:
            match[i], used = j, used | {j}
    return match


def matched_estimates(
    gt_classes: Sequence[int], gt_t: Sequence[np.ndarray], detections: Sequence[Detection], K: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Each instance's matched pose (R, t) as float64 numpy (`match_detections`), None when undetected."""
    match = match_detections(gt_classes, gt_t, detections, K)
    return [None if j is None else (detections[j].R.double().numpy(), detections[j].t.double().numpy()) for j in match]


def batch_instances(batch: dict[str, Any]) -> Iterator[tuple[int, list[int], list[tuple[np.ndarray, np.ndarray]]]]:
    """(row, obj_ids, poses) of each image of a collated batch, real instances only."""
    valid = batch["valid"].numpy()
    for b in range(valid.shape[0]):
        m = np.flatnonzero(valid[b])
        ids = [int(i) for i in batch["obj_ids"][b, m]]
        poses = [(batch["R"][b, i].double().numpy(), batch["t"][b, i].double().numpy()) for i in m]
        yield b, ids, poses
