"""Evaluate pose predictions against a dataset: per-instance records -> train.metrics report.

Matching (the method leaves it implicit; this is ours, stated so numbers can be compared):
each ground-truth instance is matched to at most one detection of its own class, greedily by
increasing distance between the projected centres, each detection used once; an instance left
without a detection is a failure in every metric (error = inf). Errors are measured in the image
as stored (2D-Proj in its pixels, with its K), not at the network's input size.

Detection rates (train.matching.detected_flags; the report's detected_pct and detected_any_class_pct):
per instance, ``detected`` says its matched detection's projected centre lies within half the
instance's apparent size of its own projected centre, distance <= 0.5 * sqrt(fx * fy) * diameter / t_z
pixels, in the network input's K (the matching's); a match farther away keeps its pose errors but is
not a detection. ``detected_any_class`` applies the same gate to the same greedy matching with the
classes ignored (each detection used once): whether the method found something there at all.

Classification accuracy (several classes only): the class the method predicts at the instance
(train.methods.base.Method.predicted_classes; PPN: the class with the highest confidence at the
instance's centre cell). The same prediction fills the confusion matrix (train.confusion; written as
eval/confusion.png by `evaluate_run`): the matched detection's class is the instance's own by construction.

Rotation diagnostics (train.symmetry), per detected instance: ``rotation_error_deg``, the geodesic angle
between the estimated and the true rotation; ``rotation_error_sym_deg``, the same modulo the class's
rotation group (the rotation parts of its models_info symmetries, continuous ones discretised as in
train.objects, together with the rotations that leave the bare shape unchanged, computed from its model
points: 24 for the die, a cube whose pips are only texture); and for a cube-like class (a group of 24)
``face_correct``, whether the estimate turns the same face toward the camera as the truth does (both
seen from the true position t_gt, so that only the rotation decides).

Every prediction goes through the method interface (Method.predict: detections per image), so
the evaluation serves any registered method (PPN today; further methods register in train/methods).
`evaluate_run` reads a run folder through train.run_folder.load_run.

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
import json
import math
import re
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from synthgen.core.files import atomic_open, write_text_atomic
from synthgen.dataset.bop_io import pose_to_bop
from train import metrics
from train.data import make_loader
from train.decode import Detection
from train.matching import batch_instances, detected_flags, match_detections, matched_estimates
from train.methods.base import Method
from train.objects import ObjectSet
from train.pose_stats import PoseStatistics, pose_statistics
from train.run_folder import RunError, load_run, resolve_split
from train.symmetry import (
    CUBE_GROUP_ORDER,
    face_toward_camera,
    geodesic_deg,
    object_rotation_group,
    rotation_error_modulo,
)

__all__ = [
    "BOP_RESULTS_HEADER",
    "RECORD_FIELDS",
    "MeanPoseBaseline",
    "PoseStatistics",
    "batch_instances",
    "bop_image_ids",
    "bop_result_rows",
    "evaluate_model",
    "evaluate_run",
    "instance_records",
    "match_detections",
    "matched_estimates",
    "pose_statistics",
    "require_detector",
    "write_bop_results",
    "write_diagnostics",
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
    """train.metrics.build_report records for one image's instances.

    Args:
        objects: the run's classes.
        K_source: (3, 3) intrinsics of the image as stored.
        gt_obj_ids: BOP ids. gt_poses: (R, t metres) per instance.
        estimates: (R, t) per instance, None for an undetected one.
        predicted_classes: optional predicted class index per instance (classification accuracy,
            the confusion matrix).
        key: the sample key, kept in the record.
        detected: optional (detected, detected_any_class) per instance, as
            train.matching.detected_flags gives them (module docstring); None: the fields are absent.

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
    loader: Iterable[dict[str, Any]],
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
        method: a train.methods.base.Method with its model in eval mode (its predict and
            predicted_classes are used; its detection threshold is its own).
        loader: batches from train.data.make_loader with input_size = method.input_size (so each
            has "K" of the input and "K_source" of the stored image).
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
        prediction = method.predict(batch["image"], batch["K"])  # its detections are on the CPU: synchronised
        seconds_per_image = (time.perf_counter() - start) / max(len(batch["key"]), 1)
        K_source = batch.get("K_source", batch["K"])
        for b, ids, gt in batch_instances(batch):
            if max_images is not None and seen >= max_images:
                break
            seen += 1
            bar.update(1)
            if bop_results is not None:
                bop_results += bop_result_rows(batch["key"][b], prediction.detections[b], objects, seconds_per_image)
            if not ids:
                continue
            classes = [objects.index_of(i) for i in ids]
            translations = [t for _, t in gt]
            K_input = batch["K"][b]
            K_np = K_input.double().numpy()
            estimates = matched_estimates(classes, translations, prediction.detections[b], K_np)
            diameters = [objects.classes[k].diameter for k in classes]
            flags = detected_flags(classes, translations, diameters, prediction.detections[b], K_np)
            predicted = method.predicted_classes(prediction, b, K_input, translations)
            Ks = K_source[b].double().numpy()
            key = batch["key"][b]
            records += instance_records(objects, Ks, ids, gt, estimates, predicted, key, flags)
            if baseline:
                base_records += instance_records(objects, Ks, ids, gt, [base.estimate(i) for i in ids], None, key)
        if max_images is not None and seen >= max_images:
            break
    bar.close()
    return records, base_records


def require_detector(method: Method, run_dir: str | Path) -> None:
    """RunError naming the run and the command to use when its method detects nothing (a MARN run)."""
    if not method.detects:
        raise RunError(
            f"{run_dir}: a {method.name} run refines given poses and detects nothing; score it with "
            f"`python -m train eval --run {run_dir} --data DIR --refine K`, or refine a PPN run's detections "
            f"with `python -m train eval --run PPN_RUN --marn {run_dir} --data DIR --refine K`"
        )


def evaluate_run(
    run_dir: str | Path,
    data: str,
    split: str | None = None,
    out_dir: str | Path | None = None,
    json_path: str | Path | None = None,
    device: str | torch.device = "cpu",
    checkpoint: str = "best",
    max_images: int | None = None,
    progress: bool = True,
    log: Any = print,
    models: str | Path | None = None,
    bop_results: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate a run's model (and the mean-pose baseline) on a dataset; print and write the tables.

    Args:
        run_dir: a folder written by `python -m train ppn` (train.loop.train_run).
        data: a dataset folder or shard URLs.
        split: the dataset split (default: "val" when the folder has one, else all shards).
        out_dir: where report.{json,csv}, baseline.{json,csv}, the per-instance records
            (records.csv, baseline_records.csv), the method's tables (method_tables.txt) and, with
            several classes, the confusion matrix (confusion.png) go (default RUN/eval); for a method
            with `diagnostics` (a callable (loader, max_images) -> dict, read in a second pass over the
            same images; the two-stage PPN's train.two_stage_diagnostics), also diagnostics.json and
            depth.png (`write_diagnostics`).
        json_path: also write the model's report JSON here (and CSV beside it).
        checkpoint: "best" (falls back to "last") or "last".
        models: the BOP models folder (default: DATA/models for a dataset folder, else the one
            recorded in the run's run.json; train.run_folder.models_folder).
        bop_results: also write every detection here as a BOP challenge results CSV
            (`write_bop_results`; module docstring for scene_id, im_id, units and time).

    Returns:
        {"report": model report, "baseline": baseline report} (train.metrics.build_report dicts), and
        "diagnostics" (the method's dict) when the method has them.

    Raises:
        train.run_folder.RunError: no run, checkpoint or models folder, naming what is missing.
    """
    from train.metrics import build_report, format_method_tables, format_report, write_report
    from train.plot import plot_confusion

    run = load_run(run_dir, device, checkpoint, models=models, data=data)
    method = run.method
    require_detector(method, run_dir)
    split = split if split is not None else resolve_split(data, "val")

    def loader() -> Iterable[dict[str, Any]]:
        return make_loader(
            data, split=split, input_size=method.input_size, max_objects=int(run.meta["max_objects"]),
            **run.settings.loader_kwargs(train=False),
        )  # fmt: skip

    bop_rows: list[dict[str, Any]] | None = [] if bop_results is not None else None
    records, base_records = evaluate_model(
        method, loader(), run.objects, run.stats, max_images, progress, bop_results=bop_rows
    )
    report, baseline = build_report(records), build_report(base_records)
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "eval"
    out.mkdir(parents=True, exist_ok=True)
    write_report(report, out / "report.json", out / "report.csv")
    write_report(baseline, out / "baseline.json", out / "baseline.csv")
    write_records(records, out / "records.csv")
    write_records(base_records, out / "baseline_records.csv")
    diagnose = getattr(method, "diagnostics", None)  # a method's own diagnostics (the two-stage PPN's)
    diagnostics = diagnose(loader(), max_images) if callable(diagnose) else None
    diagnostic_lines = [] if diagnostics is None else write_diagnostics(diagnostics, out)
    if json_path is not None:
        write_report(report, json_path, Path(json_path).with_suffix(".csv"))
    dataset = Path(str(data).rstrip("/")).name or str(data)
    tables = format_method_tables(report, dataset)
    base_tables = format_method_tables(baseline, f"{dataset}, mean-pose baseline")
    write_text_atomic(out / "method_tables.txt", f"{method.label}\n\n{tables}\n\nBaseline\n\n{base_tables}\n")
    if report["confusion"] is not None:
        plot_confusion(report["confusion"], out / "confusion.png", f"{method.label} on {dataset}")
        log(f"confusion matrix -> {out / 'confusion.png'}")
    if bop_results is not None:
        write_bop_results(bop_rows or [], bop_results)
        log(f"BOP results: {len(bop_rows or [])} detections -> {bop_results}")
    log(f"{method.label} on {data}{f' [{split}]' if split else ''}, {len(records)} instances:")
    log(tables)
    log(format_report(report))
    log("Constant mean-pose baseline (each class's mean training pose):")
    log(format_report(baseline))
    for line in diagnostic_lines:
        log(line)
    result = {"report": report, "baseline": baseline}
    if diagnostics is not None:
        result["diagnostics"] = diagnostics
    return result


def write_diagnostics(diagnostics: dict[str, Any], out: Path) -> list[str]:
    """A method's diagnostics (Method.diagnostics) -> OUT/diagnostics.json and, for the two-stage PPN's crop
    diagnostics (they have "depth_pairs_mm"), OUT/depth.png; returns the lines to print."""
    write_text_atomic(out / "diagnostics.json", json.dumps(diagnostics, indent=1, allow_nan=False) + "\n")
    lines = [f"diagnostics -> {out / 'diagnostics.json'}"]
    if "depth_pairs_mm" in diagnostics:
        from train.two_stage_diagnostics import plot_depth, summary_lines

        plot_depth(diagnostics["depth_pairs_mm"], out / "depth.png")
        lines = summary_lines(diagnostics) + [f"diagnostics -> {out / 'diagnostics.json'}, {out / 'depth.png'}"]
    return lines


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
