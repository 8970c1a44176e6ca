"""Evaluate pose predictions against a dataset: per-instance records -> train.evaluation.metrics report.

Matching (the method leaves it implicit; this is ours, stated so numbers can be compared):
each ground-truth instance is matched to at most one detection of its own class, greedily by
increasing distance between the projected centres, each detection used once; an instance left
without a detection is a failure in every metric (error = inf). Errors are measured in the image
as stored (2D-Proj in its pixels, with its K), not at the network's input size.

Detection rates (train.evaluation.matching.detected_flags; the report's detected_pct and detected_any_class_pct):
per instance, ``detected`` says its matched detection's projected centre lies within half the
instance's apparent size of its own projected centre, distance <= 0.5 * sqrt(fx * fy) * diameter / t_z
pixels, in the network input's K (the matching's); a match farther away keeps its pose errors but is
not a detection. ``detected_any_class`` applies the same gate to the same greedy matching with the
classes ignored (each detection used once): whether the method found something there at all.

Classification accuracy (several classes only): the class the method predicts at the instance
(train.method.Method.predicted_classes; PPN: the class with the highest confidence at the
instance's centre cell). The same prediction fills the confusion matrix (train.evaluation.confusion; written as
eval/confusion.png by train.run.evaluate_run): the matched detection's class is the instance's own by construction.

Rotation diagnostics (train.geometry.symmetry), per detected instance: ``rotation_error_deg``, the geodesic angle
between the estimated and the true rotation; ``rotation_error_sym_deg``, the same modulo the class's
rotation group (the rotation parts of its models_info symmetries, continuous ones discretised as in
train.data.objects, together with the rotations that leave the bare shape unchanged, computed from its model
points: 24 for the die, a cube whose pips are only texture); and for a cube-like class (a group of 24)
``face_correct``, whether the estimate turns the same face toward the camera as the truth does (both
seen from the true position t_gt, so that only the rotation decides).

Every prediction goes through the method interface (Method.predict: detections per image), so
the evaluation serves any registered method (PPN today; further methods register in train/registry.py).
train.run.evaluate_run scores a run folder (train.run.run_folder.load_run) with `evaluate_model`.

BOP challenge results (`bop_result_rows`, `write_bop_results`; `python -m train eval --bop-results
FILE.csv`): every detection the evaluation matches against (after the method's confidence threshold and
NMS) as one row of the BOP toolkit's bop19 CSV, written exactly as bop_toolkit_lib.inout.save_bop_results
writes it. scene_id / im_id come from the sample key: a key is SSSSSS_IIIIII, which for a rendered sample
is (the global shard index, the index in the shard) -- the ids `synthgen export-bop` gives it -- and for
a sample imported with `synthgen import-bop` is f"{scene_id:06d}_{im_id:06d}" of its BOP scene and image
(the same ids KEY.synthgen.json records). obj_id is the class's BOP obj_id, t is in millimetres
(synthgen.dataset.bop_io.pose_to_bop), and time is the wall time of the method's predict for the
image's batch divided by the batch size (seconds per image, the same for every row of an image).

The baseline, `MeanPoseBaseline`, predicts for every instance of a class that class's mean
training pose (mean translation, and the rotation nearest the mean rotation matrix): the score a
network must beat to have learned anything from the image.
"""

from __future__ import annotations

import csv
import math
import re
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from synthgen.core.files import atomic_open
from synthgen.dataset.bop_io import pose_to_bop
from train.data.batch import Batch
from train.data.objects import ObjectSet
from train.data.pose_stats import PoseStatistics
from train.evaluation import metrics
from train.evaluation.matching import detected_flags, matched_estimates
from train.geometry.symmetry import (
    CUBE_GROUP_ORDER,
    face_toward_camera,
    geodesic_deg,
    object_rotation_group,
    rotation_error_modulo,
)
from train.method import Detection, Method

__all__ = [
    "BOP_RESULTS_HEADER",
    "RECORD_FIELDS",
    "MeanPoseBaseline",
    "bop_image_ids",
    "bop_result_rows",
    "evaluate_model",
    "instance_records",
    "write_bop_results",
    "write_records",
]


def _errors(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, obj, K: np.ndarray, group: np.ndarray
) -> dict[str, Any]:
    pts = obj.points.astype(np.float64)
    out: dict[str, Any] = {"add_m": metrics.add(R_est, t_est, R_gt, t_gt, pts)}
    # Diagnostics beside the field's metrics: where the error comes from.
    out["t_err_m"] = float(np.linalg.norm(t_est - t_gt))
    out["z_err_m"] = float(abs(t_est[2] - t_gt[2]))
    out["rotation_error_deg"] = geodesic_deg(R_est, R_gt)
    out["rot_err_deg"] = out["rotation_error_deg"]  # the earlier records.csv column, kept for its readers
    out["rotation_error_sym_deg"] = rotation_error_modulo(R_est, R_gt, group)
    if len(group) == CUBE_GROUP_ORDER:
        out["face_correct"] = face_toward_camera(R_est, t_gt) == face_toward_camera(R_gt, t_gt)
    out["adds_m"] = metrics.adds(R_est, t_est, R_gt, t_gt, pts) if obj.symmetric else None
    try:
        out["proj2d_px"] = metrics.proj2d(R_est, t_est, R_gt, t_gt, pts, K, list(obj.symmetries))
    except ValueError:  # a prediction with points behind the camera: no projection, a failure
        out["proj2d_px"] = math.inf
    return out


def instance_records(
    objects: ObjectSet,
    K_source: np.ndarray,
    gt_obj_ids: Sequence[int],
    gt_poses: Sequence[tuple[np.ndarray, np.ndarray]],
    estimates: Sequence[tuple[np.ndarray, np.ndarray] | None],
    predicted_classes: Sequence[int | None] | None = None,
    key: str = "",
    detected: tuple[Sequence[bool], Sequence[bool]] | None = None,
) -> list[dict[str, Any]]:
    """train.evaluation.metrics.build_report records for one image's instances.

    Args:
        objects: the run's classes.
        K_source: (3, 3) intrinsics of the image as stored.
        gt_obj_ids: BOP ids. gt_poses: (R, t metres) per instance.
        estimates: (R, t) per instance, None for an undetected one.
        predicted_classes: optional predicted class index per instance (classification accuracy,
            the confusion matrix).
        key: the sample key, kept in the record.
        detected: optional (detected, detected_any_class) per instance, as
            train.evaluation.matching.detected_flags gives them (module docstring); None: the fields are absent.

    Returns:
        One dict per instance: key, obj_id, class_name, symmetric, diameter; add_m, adds_m, proj2d_px,
        t_err_m, z_err_m, rot_err_deg, rotation_error_deg, rotation_error_sym_deg (None when undetected);
        face_correct for a cube-like class (None when undetected); with several classes and
        `predicted_classes`, class_correct and predicted_class (the predicted class's name, or None);
        with `detected`, detected and detected_any_class (bool).
    """
    records = []
    for i, (obj_id, (R_gt, t_gt)) in enumerate(zip(gt_obj_ids, gt_poses, strict=True)):
        obj = objects.classes[objects.index_of(int(obj_id))]
        group = object_rotation_group(obj)
        rec: dict[str, Any] = {
            "key": key,
            "obj_id": obj.obj_id,
            "class_name": obj.name,
            "symmetric": obj.symmetric,
            "diameter": obj.diameter,
        }
        est = estimates[i]
        if est is None:
            rec.update(add_m=None, adds_m=None, proj2d_px=None, t_err_m=None, z_err_m=None, rot_err_deg=None,
                       rotation_error_deg=None, rotation_error_sym_deg=None)  # fmt: skip
            if len(group) == CUBE_GROUP_ORDER:
                rec["face_correct"] = None
        else:
            R_est, t_est = np.asarray(est[0], np.float64), np.asarray(est[1], np.float64)
            rec.update(_errors(R_est, t_est, np.asarray(R_gt, np.float64), np.asarray(t_gt, np.float64), obj,
                               K_source, group))  # fmt: skip
        if predicted_classes is not None and len(objects) > 1:
            pred = predicted_classes[i]
            rec["class_correct"] = pred is not None and pred == objects.index_of(int(obj_id))
            rec["predicted_class"] = None if pred is None else objects.classes[int(pred)].name
        if detected is not None:
            rec["detected"], rec["detected_any_class"] = bool(detected[0][i]), bool(detected[1][i])
        records.append(rec)
    return records


class MeanPoseBaseline:
    """Predicts each class's mean training pose for every instance of it (module docstring)."""

    def __init__(self, stats: PoseStatistics):
        self.stats = stats

    def estimate(self, obj_id: int) -> tuple[np.ndarray, np.ndarray] | None:
        if obj_id not in self.stats.mean_t:
            return None
        return np.asarray(self.stats.mean_R[obj_id]), np.asarray(self.stats.mean_t[obj_id])


_KEY_IDS = re.compile(r"(\d+)_(\d+)")


def bop_image_ids(key: str) -> tuple[int, int]:
    """(scene_id, im_id) of a sample key SSSSSS_IIIIII (module docstring: rendered and imported keys).

    Raises:
        ValueError: a key of another form, naming it.
    """
    m = _KEY_IDS.fullmatch(key)
    if m is None:
        raise ValueError(
            f"sample key {key!r}: --bop-results needs keys SCENE_IMAGE of digits (SSSSSS_IIIIII, as synthgen render "
            "and synthgen import-bop name samples) to give each row its scene_id and im_id; evaluate such a dataset "
            "or leave --bop-results out"
        )
    return int(m.group(1)), int(m.group(2))


def bop_result_rows(
    key: str, detections: Sequence[Detection], objects: ObjectSet, time_s: float | None = None
) -> list[dict[str, Any]]:
    """One image's detections as BOP results (the dicts bop_toolkit_lib.inout.save_bop_results takes).

    Args:
        key: the sample key (scene_id and im_id, `bop_image_ids`).
        detections: the image's detections (after the threshold and NMS), pose t in metres.
        objects: the run's classes (class index -> BOP obj_id).
        time_s: seconds the method took for this image; None: unknown (BOP's -1).

    Returns:
        [{"scene_id", "im_id", "obj_id", "score", "R" (3, 3), "t" (3, 1) millimetres, "time"}, ...],
        in the order of `detections`.
    """
    scene_id, im_id = bop_image_ids(key)
    rows = []
    for det in detections:
        R, t_mm = pose_to_bop(det.R.double().cpu().numpy(), det.t.double().cpu().numpy())
        rows.append({
            "scene_id": scene_id,
            "im_id": im_id,
            "obj_id": objects.classes[int(det.class_index)].obj_id,
            "score": float(det.confidence),
            "R": np.asarray(R, np.float64).reshape(3, 3),
            "t": np.asarray(t_mm, np.float64).reshape(3, 1),
            "time": -1 if time_s is None else float(time_s),
        })  # fmt: skip
    return rows


BOP_RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def write_bop_results(rows: Iterable[dict[str, Any]], path: str | Path) -> None:
    """BOP challenge results CSV (bop19), byte for byte as bop_toolkit_lib.inout.save_bop_results writes it.

    The header, then one line per row: scene_id,im_id,obj_id,score,R,t,time with R's 9 numbers
    (row-major) and t's 3 (mm) separated by spaces, numbers as Python's str; lines joined by a
    newline, none after the last. Written atomically.
    """
    lines = [BOP_RESULTS_HEADER]
    for res in rows:
        lines.append("{scene_id},{im_id},{obj_id},{score},{R},{t},{time}".format(
            scene_id=res["scene_id"], im_id=res["im_id"], obj_id=res["obj_id"], score=res["score"],
            R=" ".join(map(str, np.asarray(res["R"]).flatten().tolist())),
            t=" ".join(map(str, np.asarray(res["t"]).flatten().tolist())),
            time=res.get("time", -1),
        ))  # fmt: skip
    with atomic_open(path, "w", newline="") as f:
        f.write("\n".join(lines))


@torch.no_grad()
def evaluate_model(
    method: Method,
    loader: Iterable[Batch],
    objects: ObjectSet,
    stats: PoseStatistics,
    max_images: int | None = None,
    progress: bool = True,
    baseline: bool = True,
    bop_results: list[dict[str, Any]] | None = None,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Records of a method (and of the mean-pose baseline) over a loader of resized samples.

    The model's records carry detected and detected_any_class (module docstring); the baseline's do not.

    Args:
        method: a train.method.Method with its model in eval mode (its predict and
            predicted_classes are used; its detection threshold is its own).
        loader: batches (train.data.batch.Batch) from train.data.streams.make_loader with input_size =
            method.input_size (so each has K of the input and K_source of the stored image).
        objects: the run's classes. stats: its pose statistics (the baseline's mean poses).
        max_images: stop after this many images. baseline: also score the mean-pose baseline.
        bop_results: when a list, every image's detections are appended to it as BOP results
            (`bop_result_rows`), with time = the wall time of `method.predict` for the batch
            (time.perf_counter) divided by the batch size; images without ground truth included.

    Returns:
        (model records, baseline records; [] when baseline is False).
    """
    from tqdm import tqdm

    base = MeanPoseBaseline(stats)
    records: list[dict[str, Any]] = []
    base_records: list[dict[str, Any]] = []
    seen = 0
    bar = tqdm(desc="evaluate", unit="img", disable=not progress, total=max_images)
    for batch in loader:
        start = time.perf_counter()
        prediction = method.predict(batch.image, batch.K)  # its detections are on the CPU: synchronised
        seconds_per_image = (time.perf_counter() - start) / max(len(batch.key), 1)
        K_source = batch.K_stored
        for b, ids, gt in batch.instances():
            if max_images is not None and seen >= max_images:
                break
            seen += 1
            bar.update(1)
            if bop_results is not None:
                bop_results += bop_result_rows(batch.key[b], prediction.detections[b], objects, seconds_per_image)
            if not ids:
                continue
            classes = [objects.index_of(i) for i in ids]
            translations = [t for _, t in gt]
            K_input = batch.K[b]
            K_np = K_input.double().numpy()
            estimates = matched_estimates(classes, translations, prediction.detections[b], K_np)
            diameters = [objects.classes[k].diameter for k in classes]
            flags = detected_flags(classes, translations, diameters, prediction.detections[b], K_np)
            predicted = method.predicted_classes(prediction, b, K_input, translations)
            Ks = K_source[b].double().numpy()
            key = batch.key[b]
            records += instance_records(objects, Ks, ids, gt, estimates, predicted, key, flags)
            if baseline:
                base_records += instance_records(objects, Ks, ids, gt, [base.estimate(i) for i in ids], None, key)
        if max_images is not None and seen >= max_images:
            break
    bar.close()
    return records, base_records


RECORD_FIELDS = ("key", "class_name", "symmetric", "diameter", "add_m", "adds_m", "proj2d_px", "t_err_m", "z_err_m",
                 "rot_err_deg", "class_correct", "obj_id", "rotation_error_deg", "rotation_error_sym_deg",
                 "face_correct", "predicted_class", "detected", "detected_any_class")  # fmt: skip


def write_records(records: Sequence[dict[str, Any]], path: str | Path) -> None:
    """Per-instance records as CSV, atomically: errors in metres, pixels, degrees (empty = no matched
    detection); detected, detected_any_class the radius-gated flags (module docstring; empty when absent)."""
    with atomic_open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RECORD_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for rec in records:
            writer.writerow({k: "" if rec.get(k) is None else rec.get(k) for k in RECORD_FIELDS})
