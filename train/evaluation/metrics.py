"""6D pose metrics and the per-class / overall report (ADD(-S), its AUC, 2D-Proj, detected, accuracy, rotation).

Conventions: a pose (R, t) maps model to camera coordinates, ``x_cam = R @ x + t``; R is (3, 3) float,
t is (3,) float in metres; model points are (M, 3) float in metres; K is the (3, 3) OpenCV pinhole
matrix in pixels. All functions are numpy-only and return Python floats or numpy arrays.

Definitions follow bop_toolkit ``bop_toolkit_lib/pose_error.py`` (``add``, ``adi``, ``proj``) and the
YCB-Video toolbox (``evaluate_poses_keyframe.m``, ``VOCap``) for the AUC, as used in the method's
chapter 3 (section 3.4.2, Tables 3.9 and 3.10). The rotation diagnostics of the report (geodesic
errors, true and modulo the class's rotation symmetries, the die's face toward the camera) are ours,
computed per instance by train.evaluation.evaluate with train.geometry.symmetry; the confusion matrix is
train.evaluation.confusion's; the detection rates count the instances train.evaluation.matching.detected_flags
marks detected (within half their apparent size, by their own class and by any class).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from synthgen.core.files import atomic_open, write_text_atomic
from synthgen.core.geometry import project_points
from train.evaluation.confusion import class_order, confusion_summary

__all__ = [
    "ADD_FRACTION",
    "ADD_THRESHOLD_M",
    "AUC_MAX_THRESHOLD_M",
    "METHOD_TABLE_3_9",
    "METHOD_TABLE_3_10",
    "PROJ2D_THRESHOLD_PX",
    "REPORT_COLUMNS",
    "ROTATION_COLUMNS",
    "ROTATION_THRESHOLDS_DEG",
    "add",
    "add_batch",
    "add_or_adds",
    "adds",
    "adds_batch",
    "auc_ycb",
    "build_report",
    "classification_accuracy",
    "correct_2cm",
    "correct_add",
    "correct_proj2d",
    "format_method_tables",
    "format_report",
    "proj2d",
    "rotation_shares",
    "write_iteration_reports",
    "write_report",
]

ADD_FRACTION = 0.1  # ADD(-S) correct below 10% of the model diameter (method, section 3.4.2)
ADD_THRESHOLD_M = 0.02  # YCB-style absolute ADD(-S) threshold, 2 cm (Table 3.1)
AUC_MAX_THRESHOLD_M = 0.1  # ADD(-S) AUC integrates the accuracy curve over 0..10 cm (YCB-Video toolbox)
PROJ2D_THRESHOLD_PX = 5.0  # 2D-Proj correct below 5 px

# (key, header) of every metric column of a report row, in table order.
REPORT_COLUMNS: tuple[tuple[str, str], ...] = (
    ("n", "n"),
    ("add_s_10pct", "ADD(-S)"),
    ("add_s_2cm", "ADD(-S)<2cm"),
    ("add_s_auc", "ADD(-S) AUC"),
    ("add_auc", "ADD AUC"),
    ("proj2d_5px", "2D-Proj"),
    ("detected_pct", "Detected"),
    ("detected_any_class_pct", "Det(any)"),
    ("class_acc", "Accuracy"),
)

ROTATION_THRESHOLDS_DEG = (15.0, 30.0, 45.0)  # shares of rotation errors within these angles

# (key, header) of the rotation diagnostics of a report row (detected instances only), in table order.
ROTATION_COLUMNS: tuple[tuple[str, str], ...] = (
    ("n_rot", "n det"),
    ("rot_median_deg", "median"),
    ("rot_sym_median_deg", "median sym"),
    *((f"rot_within_{th:g}", f"<={th:g}") for th in ROTATION_THRESHOLDS_DEG),
    *((f"rot_sym_within_{th:g}", f"sym<={th:g}") for th in ROTATION_THRESHOLDS_DEG),
    ("face_acc", "face"),
)

# The method's own layout: (key, header) of Table 3.9 (per dataset) and Table 3.10 (per class). Its
# "ADD AUC" is the ADD(-S) AUC of section 3.4.2 (equal to the ADD AUC for a class without symmetries).
METHOD_TABLE_3_9: tuple[tuple[str, str], ...] = (
    ("add_s_10pct", "ADD(-S)"),
    ("add_s_auc", "ADD AUC"),
    ("proj2d_5px", "2D-Proj"),
    ("class_acc", "Accuracy"),
)
METHOD_TABLE_3_10 = METHOD_TABLE_3_9[:3]


# --------------------------------------------------------------------------- validation helpers


def _as_points(points: Any) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"points must be (M, 3) with M >= 1, got {pts.shape}")
    return pts


def _as_pose(R: Any, t: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if t.shape == (3, 1):
        t = t[:, 0]
    if R.shape != (3, 3):
        raise ValueError(f"R_{name} must be 3x3, got {R.shape}")
    if t.shape != (3,):
        raise ValueError(f"t_{name} must be (3,) or (3, 1), got {t.shape}")
    return R, t


def _as_pose_batch(R: Any, t: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"R_{name} must be (N, 3, 3), got {R.shape}")
    if t.ndim == 3 and t.shape[1:] == (3, 1):
        t = t[..., 0]
    if t.shape != (R.shape[0], 3):
        raise ValueError(f"t_{name} must be (N, 3) with N = {R.shape[0]}, got {t.shape}")
    return R, t


def _transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(M, 3) model points -> (..., M, 3) camera points for R (..., 3, 3), t (..., 3)."""
    return np.einsum("...ij,mj->...mi", R, points) + t[..., None, :]


# --------------------------------------------------------------------------- 3D errors


def add_batch(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, points: Any) -> np.ndarray:
    """ADD (average distance of model points) for N pose pairs; bop_toolkit ``pose_error.add``.

    ``e = mean_x ||(R_gt x + t_gt) - (R_est x + t_est)||_2``.

    Args:
        R_est, R_gt: (N, 3, 3) float rotations, model -> camera.
        t_est, t_gt: (N, 3) float translations, metres.
        points: (M, 3) float model points, metres.

    Returns:
        (N,) float64 errors in metres.

    Raises:
        ValueError: on a bad shape.
    """
    pts = _as_points(points)
    R_est, t_est = _as_pose_batch(R_est, t_est, "est")
    R_gt, t_gt = _as_pose_batch(R_gt, t_gt, "gt")
    if R_est.shape != R_gt.shape:
        raise ValueError(f"R_est and R_gt must have the same batch size, got {R_est.shape} and {R_gt.shape}")
    diff = _transform(pts, R_gt, t_gt) - _transform(pts, R_est, t_est)
    return np.linalg.norm(diff, axis=-1).mean(axis=-1)


def add(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, points: Any) -> float:
    """ADD for one pose pair; see :func:`add_batch`. R (3, 3), t (3,) metres, points (M, 3) metres -> metres."""
    R_est, t_est = _as_pose(R_est, t_est, "est")
    R_gt, t_gt = _as_pose(R_gt, t_gt, "gt")
    return float(add_batch(R_est[None], t_est[None], R_gt[None], t_gt[None], points)[0])


def adds(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, points: Any) -> float:
    """ADD-S (closest-point average distance) for one pose pair; bop_toolkit ``pose_error.adi``.

    ``e = mean_{x1} min_{x2} ||(R_gt x1 + t_gt) - (R_est x2 + t_est)||_2``. As in bop_toolkit, a
    cKDTree is built on the estimated transformed points and queried with the ground-truth ones.

    Args:
        R_est, R_gt: (3, 3) float rotations, model -> camera.
        t_est, t_gt: (3,) float translations, metres.
        points: (M, 3) float model points, metres.

    Returns:
        The error in metres (float); never larger than :func:`add` of the same poses.
    """
    pts = _as_points(points)
    R_est, t_est = _as_pose(R_est, t_est, "est")
    R_gt, t_gt = _as_pose(R_gt, t_gt, "gt")
    tree = cKDTree(_transform(pts, R_est, t_est))
    dists, _ = tree.query(_transform(pts, R_gt, t_gt), k=1)
    return float(np.mean(dists))


def adds_batch(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, points: Any) -> np.ndarray:
    """ADD-S for N pose pairs; see :func:`adds`. R (N, 3, 3), t (N, 3) metres, points (M, 3) -> (N,) metres."""
    pts = _as_points(points)
    R_est, t_est = _as_pose_batch(R_est, t_est, "est")
    R_gt, t_gt = _as_pose_batch(R_gt, t_gt, "gt")
    if R_est.shape != R_gt.shape:
        raise ValueError(f"R_est and R_gt must have the same batch size, got {R_est.shape} and {R_gt.shape}")
    # One tree per estimate: a KD-tree cannot be shared across different point clouds.
    return np.array([adds(R_est[i], t_est[i], R_gt[i], t_gt[i], pts) for i in range(R_est.shape[0])])


def add_or_adds(R_est: Any, t_est: Any, R_gt: Any, t_gt: Any, points: Any, symmetric: bool) -> float:
    """ADD(-S): :func:`adds` for a symmetric class, else :func:`add` (method section 3.4.2). Metres."""
    fn = adds if symmetric else add
    return fn(R_est, t_est, R_gt, t_gt, points)


# --------------------------------------------------------------------------- 2D error


def proj2d(
    R_est: Any,
    t_est: Any,
    R_gt: Any,
    t_gt: Any,
    points: Any,
    K: Any,
    symmetries: Sequence[Any] | None = None,
) -> float:
    """2D projection error; bop_toolkit ``pose_error.proj``, minimised over the class's symmetries.

    ``e = min_S mean_x ||pi(K, R_est x + t_est) - pi(K, T_gt S x)||_2`` where ``pi`` is the pinhole
    projection, ``T_gt = [R_gt|t_gt]`` and S runs over the identity and the given symmetries (each a
    (4, 4) model-frame transform, translation in metres), i.e. over all equivalent ground-truth poses,
    as in the method ("computed against all possible ground truth poses, and the lowest value is used").

    Args:
        R_est, R_gt: (3, 3) float rotations, model -> camera.
        t_est, t_gt: (3,) float translations, metres.
        points: (M, 3) float model points, metres; all must lie in front of both cameras.
        K: (3, 3) float camera matrix, pixels.
        symmetries: optional sequence of (4, 4) float model-frame symmetry transforms.

    Returns:
        The error in pixels (float).

    Raises:
        ValueError: on a bad shape or a point at or behind the camera plane (z <= 0).
    """
    pts = _as_points(points)
    R_est, t_est = _as_pose(R_est, t_est, "est")
    R_gt, t_gt = _as_pose(R_gt, t_gt, "gt")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    syms = [np.eye(4)]
    for i, S in enumerate(symmetries or ()):
        S = np.asarray(S, dtype=np.float64)
        if S.shape != (4, 4):
            raise ValueError(f"symmetries[{i}] must be 4x4, got {S.shape}")
        syms.append(S)
    S = np.stack(syms)  # (S, 4, 4)
    R_sym = R_gt @ S[:, :3, :3]  # (S, 3, 3): pose T_gt @ S
    t_sym = S[:, :3, 3] @ R_gt.T + t_gt  # (S, 3)
    cam_gt = _transform(pts, R_sym, t_sym)  # (S, M, 3)
    cam_est = _transform(pts, R_est, t_est)  # (M, 3)
    if np.any(cam_gt[..., 2] <= 0) or np.any(cam_est[..., 2] <= 0):
        raise ValueError("proj2d: some model points are at or behind the camera (z <= 0); cannot project")
    uv_gt = _project(cam_gt, K)
    uv_est = _project(cam_est, K)
    err = np.linalg.norm(uv_gt - uv_est[None], axis=-1).mean(axis=-1)  # (S,)
    return float(err.min())


def _project(cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 3) camera points -> (..., 2) pixels (synthgen.core.geometry.project_points on any leading shape)."""
    return project_points(cam.reshape(-1, 3), K).reshape(*cam.shape[:-1], 2)


# --------------------------------------------------------------------------- thresholds


def correct_add(err: Any, diameter: Any, fraction: float = ADD_FRACTION) -> np.ndarray | bool:
    """ADD(-S) correctness: ``err < fraction * diameter`` (both metres). inf / NaN errors are wrong."""
    res = np.asarray(err, dtype=np.float64) < fraction * np.asarray(diameter, dtype=np.float64)
    return bool(res) if res.ndim == 0 else res


def correct_2cm(err: Any) -> np.ndarray | bool:
    """YCB-style ADD(-S) correctness: ``err < 0.02`` m (the toolbox's ``d < 0.02``)."""
    res = np.asarray(err, dtype=np.float64) < ADD_THRESHOLD_M
    return bool(res) if res.ndim == 0 else res


def correct_proj2d(err_px: Any, threshold: float = PROJ2D_THRESHOLD_PX) -> np.ndarray | bool:
    """2D-Proj correctness: ``err_px < threshold`` pixels (5 px in the method)."""
    res = np.asarray(err_px, dtype=np.float64) < threshold
    return bool(res) if res.ndim == 0 else res


# --------------------------------------------------------------------------- AUC, accuracy


def auc_ycb(errors_m: Iterable[float], max_threshold: float = AUC_MAX_THRESHOLD_M) -> float:
    """Area under the accuracy-threshold curve, exactly as the YCB-Video toolbox computes it.

    From ``evaluate_poses_keyframe.m`` and its ``VOCap(rec, prec)``:

    1. ``d = sort(errors)``; failed detections (inf, NaN here) stay in ``n``;
       ``accuracy = (1..n) / n``.
    2. Errors ``d > max_threshold`` are dropped with their accuracies (the toolbox sets them to inf
       and keeps ``isfinite``); an error equal to ``max_threshold`` is kept.
    3. ``mrec = [0, d, max_threshold]``, ``mpre = [0, accuracy, accuracy[-1]]``.
    4. ``mpre[i] = max(mpre[i], mpre[i-1])`` left to right (a no-op: accuracy never decreases).
    5. ``i`` = indices where ``mrec`` changes; ``ap = sum((mrec[i] - mrec[i-1]) * mpre[i]) / max_threshold``
       (the toolbox's ``* 10`` for 0.1 m).

    Note the right-endpoint rule credits each interval ``(d[k-1], d[k]]`` with the accuracy reached *at*
    ``d[k]``, so the value exceeds the exact area under the step curve by ``d_last / (n * max_threshold)``
    (at most ``1/n``): e.g. one error of 0.05 m gives 1.0, not 0.5. Kept for comparability with
    published YCB-Video numbers.

    Args:
        errors_m: per-instance ADD or ADD-S errors, metres; inf or NaN for a failed detection.
        max_threshold: upper end of the threshold range, metres (> 0).

    Returns:
        AUC in [0, 1] (float); 0.0 when there are no errors or none is <= max_threshold.

    Raises:
        ValueError: on a negative error or a non-positive max_threshold.
    """
    if not max_threshold > 0:
        raise ValueError(f"max_threshold must be > 0, got {max_threshold}")
    e = np.asarray(list(errors_m) if not isinstance(errors_m, np.ndarray) else errors_m, dtype=np.float64).ravel()
    e = np.where(np.isnan(e), np.inf, e)
    if np.any(e < 0):
        raise ValueError(f"errors must be >= 0, got min {e.min()}")
    n = e.size
    if n == 0:
        return 0.0
    d = np.sort(e)
    accuracy = np.arange(1, n + 1, dtype=np.float64) / n
    keep = d <= max_threshold
    if not np.any(keep):
        return 0.0
    rec, prec = d[keep], accuracy[keep]
    mrec = np.concatenate(([0.0], rec, [max_threshold]))
    mpre = np.maximum.accumulate(np.concatenate(([0.0], prec, [prec[-1]])))
    i = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_threshold)


def classification_accuracy(pred_labels: Any, true_labels: Any) -> float:
    """Fraction in [0, 1] of ``pred_labels == true_labels``; (N,) arrays of any comparable dtype, N >= 1."""
    pred = np.asarray(pred_labels)
    true = np.asarray(true_labels)
    if pred.shape != true.shape or pred.ndim != 1 or pred.size == 0:
        raise ValueError(f"labels must be two (N,) arrays with N >= 1, got {pred.shape} and {true.shape}")
    return float(np.mean(pred == true))


def rotation_shares(errors_deg: Iterable[float], thresholds: Sequence[float] = ROTATION_THRESHOLDS_DEG) -> list[float]:
    """Percent of rotation errors within each threshold (``error <= threshold``, degrees); [] thresholds give [].

    Args:
        errors_deg: (N,) errors in degrees, N >= 1; inf or NaN (no estimate) is never within.

    Raises:
        ValueError: on no errors.
    """
    e = np.asarray(list(errors_deg), np.float64).ravel()
    if e.size == 0:
        raise ValueError("rotation_shares: no errors")
    return [100.0 * float(np.mean(e <= th)) for th in thresholds]


# --------------------------------------------------------------------------- report


def _error(rec: Mapping[str, Any], key: str) -> float:
    # A missing or None error means the instance was not detected: it counts as a failure.
    v = rec.get(key)
    return math.inf if v is None else float(v)


def _percent_true(recs: list[Mapping[str, Any]], key: str) -> float | None:
    """Percent of the records whose boolean `key` is true, over those that have it; None when none has it."""
    vals = [bool(r[key]) for r in recs if r.get(key) is not None]
    return 100.0 * float(np.mean(vals)) if vals else None


def _metrics_row(recs: list[Mapping[str, Any]]) -> dict[str, Any]:
    sym = np.array([bool(r["symmetric"]) for r in recs])
    add_e = np.array([_error(r, "add_m") for r in recs])
    adds_e = np.array([_error(r, "adds_m") for r in recs])
    addx = np.where(sym, adds_e, add_e)  # ADD(-S)
    diam = np.array([float(r["diameter"]) for r in recs])
    proj = np.array([_error(r, "proj2d_px") for r in recs])
    return {
        "n": len(recs),
        "add_s_10pct": 100.0 * float(np.mean(correct_add(addx, diam))),
        "add_s_2cm": 100.0 * float(np.mean(correct_2cm(addx))),
        "add_s_auc": 100.0 * auc_ycb(addx),
        "add_auc": 100.0 * auc_ycb(add_e),
        "proj2d_5px": 100.0 * float(np.mean(correct_proj2d(proj))),
        "detected_pct": _percent_true(recs, "detected"),
        "detected_any_class_pct": _percent_true(recs, "detected_any_class"),
        "class_acc": _percent_true(recs, "class_correct"),
    }


def _rotation_row(recs: list[Mapping[str, Any]]) -> dict[str, Any]:
    # Over the detected instances: what the network learned about rotation where it made an estimate
    # (the misses are already failures in every pose metric). None where no instance has the field.
    true = [float(r["rotation_error_deg"]) for r in recs if r.get("rotation_error_deg") is not None]
    sym = [float(r["rotation_error_sym_deg"]) for r in recs if r.get("rotation_error_sym_deg") is not None]
    faces = [bool(r["face_correct"]) for r in recs if r.get("face_correct") is not None]
    row: dict[str, Any] = {
        "n_rot": len(true),
        "rot_median_deg": float(np.median(true)) if true else None,
        "rot_sym_median_deg": float(np.median(sym)) if sym else None,
    }
    for prefix, errors in (("rot_within", true), ("rot_sym_within", sym)):
        shares = rotation_shares(errors) if errors else [None] * len(ROTATION_THRESHOLDS_DEG)
        row.update({f"{prefix}_{th:g}": v for th, v in zip(ROTATION_THRESHOLDS_DEG, shares, strict=True)})
    row["face_acc"] = 100.0 * float(np.mean(faces)) if faces else None
    return row


def build_report(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per-class and overall pose tables from per-instance records (Tables 3.9 / 3.10 of the method).

    Each record: ``class_name`` (str), ``symmetric`` (bool), ``diameter`` (metres), ``add_m``,
    ``adds_m`` (metres), ``proj2d_px`` (pixels), optional ``class_correct``, ``detected`` and
    ``detected_any_class`` (bool; train.evaluation.evaluate, train.evaluation.matching.detected_flags).
    A missing or None
    error is a failed detection (inf). Per row, in percent: ADD(-S) < 10% diameter, ADD(-S) < 2 cm,
    ADD(-S) AUC and ADD AUC over 0-10 cm (:func:`auc_ycb`), 2D-Proj < 5 px, ``detected_pct`` and
    ``detected_any_class_pct`` (instances detected within half their apparent size, by their own class
    and by any class), classification accuracy; each of the last three over the row's records that have
    the field, None when none has it. ``n`` is the instance count.

    Rotation diagnostics (:data:`ROTATION_COLUMNS`), over the detected instances only (``n_rot`` of them),
    from the optional record fields ``rotation_error_deg`` and ``rotation_error_sym_deg`` (degrees, true
    and modulo the class's rotation symmetries; None when undetected) and ``face_correct`` (bool, cube-like
    classes): the median errors in degrees, the percent within 15, 30 and 45 degrees
    (:func:`rotation_shares`) and the percent of right faces toward the camera; None where no record of
    the row has the field. Optional ``obj_id`` orders the classes, optional ``predicted_class`` (a name
    or None) feeds the confusion matrix.

    Returns:
        ``{"per_class": [row, ...], "overall": {"class_mean": row, "pooled": row}, "thresholds": {...},
        "confusion": train.evaluation.confusion.confusion_summary(records)}`` (None for fewer than two classes or no
        ``predicted_class``); a row holds ``class_name`` (per-class rows), ``symmetric``, the
        :data:`REPORT_COLUMNS` and the :data:`ROTATION_COLUMNS` keys. ``class_mean`` averages the
        per-class values (how the method reports "MEAN", Table 3.10; ``n`` and ``n_rot`` are totals);
        ``pooled`` computes each metric over all instances together. Classes are in
        train.evaluation.confusion.class_order (by obj_id when the records carry it, each parent before its child).

    Raises:
        ValueError: on no records, a missing field, or a class marked both symmetric and not.
    """
    if not records:
        raise ValueError("build_report: no records")
    by_class: dict[str, list[Mapping[str, Any]]] = {}
    for i, rec in enumerate(records):
        for key in ("class_name", "symmetric", "diameter"):
            if key not in rec:
                raise ValueError(f"records[{i}]: missing field {key!r} (expected {key}, see build_report)")
        by_class.setdefault(str(rec["class_name"]), []).append(rec)
    obj_ids = {str(r["class_name"]): int(r["obj_id"]) for r in records if r.get("obj_id") is not None}
    per_class = []
    for name in class_order(list(by_class), obj_ids):
        recs = by_class[name]
        syms = {bool(r["symmetric"]) for r in recs}
        if len(syms) != 1:
            raise ValueError(f"class {name!r}: records disagree on 'symmetric' (expected one value per class)")
        per_class.append({"class_name": name, "symmetric": syms.pop(), **_metrics_row(recs), **_rotation_row(recs)})
    class_mean: dict[str, Any] = {"class_name": "MEAN", "symmetric": None, "n": len(records)}
    for key, _ in REPORT_COLUMNS[1:] + ROTATION_COLUMNS[1:]:
        vals = [row[key] for row in per_class if row[key] is not None]
        class_mean[key] = float(np.mean(vals)) if vals else None
    class_mean["n_rot"] = sum(row["n_rot"] for row in per_class)
    pooled = {"class_name": "ALL", "symmetric": None, **_metrics_row(list(records)), **_rotation_row(list(records))}
    return {
        "per_class": per_class,
        "overall": {"class_mean": class_mean, "pooled": pooled},
        "thresholds": {
            "add_fraction_of_diameter": ADD_FRACTION,
            "add_abs_m": ADD_THRESHOLD_M,
            "auc_max_m": AUC_MAX_THRESHOLD_M,
            "proj2d_px": PROJ2D_THRESHOLD_PX,
            "rotation_deg": list(ROTATION_THRESHOLDS_DEG),
        },
        "confusion": confusion_summary(records),
    }


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, int):
        return str(v)
    return f"{v:.2f}"


def _table(title: str, first: str, rows: Sequence[Mapping[str, Any]], columns: Sequence[tuple[str, str]]) -> str:
    header = [first] + [h for _, h in columns]
    body = [[str(r["class_name"])] + [_fmt(r.get(k)) for k, _ in columns] for r in rows]
    widths = [max(len(line[c]) for line in [header, *body]) for c in range(len(header))]
    lines = [title]
    for line in [header, *body]:
        cells = [line[0].ljust(widths[0])] + [cell.rjust(w) for cell, w in zip(line[1:], widths[1:], strict=True)]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def _parent_child_lines(confusion: Mapping[str, Any] | None) -> str | None:
    if not confusion or not confusion["parent_child"]:
        return None
    lines = ["Parent <-> child confusion (% of the true class's instances predicted as the other one)"]
    for pair in confusion["parent_child"]:
        lines.append(
            f"{pair['parent']} -> {pair['child']}: {_fmt(pair['parent_as_child'])} (n {pair['n_parent']});  "
            f"{pair['child']} -> {pair['parent']}: {_fmt(pair['child_as_parent'])} (n {pair['n_child']})"
        )
    return "\n".join(lines)


def format_report(report: Mapping[str, Any]) -> str:
    """Aligned text tables of a :func:`build_report` result: overall and per class (the method's Tables 3.9
    and 3.10, with every column of the report), the rotation diagnostics, the parent/child confusion.

    Pose values in %; rotation medians in degrees, shares in %.
    """
    th = report["thresholds"]
    note = (
        f"ADD(-S): < {th['add_fraction_of_diameter']:.0%} diameter; ADD(-S)<2cm: < {th['add_abs_m'] * 100:g} cm; "
        f"AUC: 0-{th['auc_max_m'] * 100:g} cm (YCB-Video toolbox); 2D-Proj: < {th['proj2d_px']:g} px; "
        "Detected / Det(any): a detection of the class / of any class within half the apparent size. All in %."
    )
    overall = [report["overall"]["class_mean"], report["overall"]["pooled"]]
    per_class = [*report["per_class"], report["overall"]["class_mean"]]
    rotation = [*report["per_class"], *overall]
    parts = [
        _table("Overall, Table 3.9 layout (MEAN: average over classes; ALL: all instances pooled)", "Set", overall,
               REPORT_COLUMNS),
        _table("Per class, Table 3.10 layout (each parent beside its child; MEAN last)", "Objects", per_class,
               REPORT_COLUMNS),
        _table(
            "Rotation, detected instances: median geodesic error (degrees) and % within 15/30/45 degrees\n"
            "(sym: modulo the class's rotation symmetries, listed and geometric; face: % showing the camera the right "
            "face, cube-like classes)",
            "Objects", rotation, ROTATION_COLUMNS,
        ),
    ]  # fmt: skip
    pairs = _parent_child_lines(report.get("confusion"))
    if pairs is not None:
        parts.append(pairs)
    parts.append(note)
    return "\n\n".join(parts)


def format_method_tables(report: Mapping[str, Any], dataset: str = "this dataset") -> str:
    """The method's own two tables from a :func:`build_report` result, its columns only, values in %.

    Table 3.9: one row for `dataset` (the class mean: "averaged over all object classes"), ADD(-S),
    ADD AUC, 2D-Proj, Accuracy. Table 3.10: ADD(-S), ADD AUC, 2D-Proj per class, MEAN last. "ADD AUC"
    is the ADD(-S) AUC of the method's section 3.4.2 (report key ``add_s_auc``).
    """
    mean = report["overall"]["class_mean"]
    return "\n\n".join(
        [
            _table("Table 3.9 (overall)", "Dataset", [{**mean, "class_name": dataset}], METHOD_TABLE_3_9),
            _table("Table 3.10 (per class)", "Objects", [*report["per_class"], mean], METHOD_TABLE_3_10),
        ]
    )


def _report_csv_fields() -> list[str]:
    return ["class_name", "symmetric"] + [k for k, _ in REPORT_COLUMNS + ROTATION_COLUMNS]


def _report_csv_rows(report: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """The CSV rows of a :func:`build_report` result: one per class, then MEAN, then ALL."""
    return [*report["per_class"], report["overall"]["class_mean"], report["overall"]["pooled"]]


def _csv_cells(row: Mapping[str, Any], fields: Sequence[str]) -> dict[str, Any]:
    """A report row's CSV cells for `fields`: missing values (None) as empty cells."""
    return {k: ("" if row.get(k) is None else row[k]) for k in fields}


def write_report(report: Mapping[str, Any], json_path: str | Path, csv_path: str | Path) -> None:
    """Write a :func:`build_report` result as JSON (the whole dict) and CSV (one row per class, MEAN, ALL;
    the pose and the rotation columns).

    Missing values are JSON ``null`` and empty CSV cells. Parent folders are created; both files are
    written atomically (synthgen.core.files).
    """
    json_path, csv_path = Path(json_path), Path(csv_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(json_path, json.dumps(report, indent=2, allow_nan=False) + "\n")
    fields = _report_csv_fields()
    with atomic_open(csv_path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        for row in _report_csv_rows(report):
            writer.writerow(_csv_cells(row, fields))


def write_iteration_reports(
    reports: Sequence[Mapping[str, Any]],
    json_path: str | Path,
    csv_path: str | Path,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write one :func:`build_report` result per refinement iteration 0..K as JSON and CSV.

    JSON: ``{"iterations": [{"iteration": k, **report_k}, ...], **extra}``, every report whole (the
    same overall and per-class tables as :func:`write_report`'s). CSV: :func:`write_report`'s rows
    (per class, MEAN, ALL) of each iteration in turn, each led by an ``iteration`` column. Missing
    values are JSON ``null`` and empty CSV cells; parent folders are created, files written atomically.

    Args:
        reports: build_report results, reports[k] after k iterations (0: the poses before refinement).
        extra: more top-level JSON fields (finite numbers, strings, lists; no NaN).

    Returns:
        The JSON document written.

    Raises:
        ValueError: a NaN or infinite number in `extra` or a report (JSON has none).
    """
    json_path, csv_path = Path(json_path), Path(csv_path)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    document = {"iterations": [{"iteration": k, **report} for k, report in enumerate(reports)], **(extra or {})}
    write_text_atomic(json_path, json.dumps(document, indent=1, allow_nan=False) + "\n")
    fields = ["iteration", *_report_csv_fields()]
    with atomic_open(csv_path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        for k, report in enumerate(reports):
            for row in _report_csv_rows(report):
                writer.writerow({"iteration": k, **_csv_cells(row, fields[1:])})
    return document
