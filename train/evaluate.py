"""Evaluate pose predictions against a dataset: per-instance records -> train.metrics report.

Matching (the method leaves it implicit; this is ours, stated so numbers can be compared):
each ground-truth instance is matched to at most one detection of its own class, greedily by
increasing distance between the projected centres, each detection used once; an instance left
without a detection is a failure in every metric (error = inf). Errors are measured in the image
as stored (2D-Proj in its pixels, with its K), not at the network's input size.

Classification accuracy (several classes only): the class the method predicts at the instance
(train.methods.base.Method.predicted_classes; PPN: the class with the highest confidence at the
instance's centre cell).

Every prediction goes through the method interface (Method.predict: detections per image), so
the evaluation serves any registered method (PPN today; further methods register in train/methods).
`evaluate_run` reads a run folder through train.run_folder.load_run.

The baseline, `MeanPoseBaseline`, predicts for every instance of a class that class's mean
training pose (mean translation, and the rotation nearest the mean rotation matrix): the score a
network must beat to have learned anything from the image.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from synthgen.core.files import atomic_open
from synthgen.core.geometry import project_points
from train import metrics
from train.data import make_loader
from train.decode import Detection
from train.methods.base import Method
from train.objects import ObjectSet
from train.pose_stats import PoseStatistics, pose_statistics
from train.run_folder import load_run, resolve_split

__all__ = [
    "RECORD_FIELDS",
    "MeanPoseBaseline",
    "PoseStatistics",
    "batch_instances",
    "evaluate_model",
    "evaluate_run",
    "instance_records",
    "match_detections",
    "matched_estimates",
    "pose_statistics",
    "write_records",
]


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


def _errors(
    R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, obj, K: np.ndarray
) -> dict[str, float]:
    pts = obj.points.astype(np.float64)
    out = {"add_m": metrics.add(R_est, t_est, R_gt, t_gt, pts)}
    # Diagnostics beside the field's metrics: where the error comes from.
    out["t_err_m"] = float(np.linalg.norm(t_est - t_gt))
    out["z_err_m"] = float(abs(t_est[2] - t_gt[2]))
    cos = (np.trace(R_est @ R_gt.T) - 1.0) / 2.0
    out["rot_err_deg"] = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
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
) -> list[dict[str, Any]]:
    """train.metrics.build_report records for one image's instances.

    Args:
        objects: the run's classes.
        K_source: (3, 3) intrinsics of the image as stored.
        gt_obj_ids: BOP ids. gt_poses: (R, t metres) per instance.
        estimates: (R, t) per instance, None for an undetected one.
        predicted_classes: optional predicted class index per instance (classification accuracy).
        key: the sample key, kept in the record.
    """
    records = []
    for i, (obj_id, (R_gt, t_gt)) in enumerate(zip(gt_obj_ids, gt_poses, strict=True)):
        obj = objects.classes[objects.index_of(int(obj_id))]
        rec: dict[str, Any] = {
            "key": key,
            "class_name": obj.name,
            "symmetric": obj.symmetric,
            "diameter": obj.diameter,
        }
        est = estimates[i]
        if est is None:
            rec.update(add_m=None, adds_m=None, proj2d_px=None, t_err_m=None, z_err_m=None, rot_err_deg=None)
        else:
            rec.update(
                _errors(np.asarray(est[0], np.float64), np.asarray(est[1], np.float64), R_gt, t_gt, obj, K_source)
            )
        if predicted_classes is not None and len(objects) > 1:
            pred = predicted_classes[i]
            rec["class_correct"] = pred is not None and pred == objects.index_of(int(obj_id))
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


def batch_instances(batch: dict[str, Any]) -> Iterator[tuple[int, list[int], list[tuple[np.ndarray, np.ndarray]]]]:
    """(row, obj_ids, poses) of each image of a collated batch, real instances only."""
    valid = batch["valid"].numpy()
    for b in range(valid.shape[0]):
        m = np.flatnonzero(valid[b])
        ids = [int(i) for i in batch["obj_ids"][b, m]]
        poses = [(batch["R"][b, i].double().numpy(), batch["t"][b, i].double().numpy()) for i in m]
        yield b, ids, poses


@torch.no_grad()
def evaluate_model(
    method: Method,
    loader: Iterable[dict[str, Any]],
    objects: ObjectSet,
    stats: PoseStatistics,
    max_images: int | None = None,
    progress: bool = True,
    baseline: bool = True,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Records of a method (and of the mean-pose baseline) over a loader of resized samples.

    Args:
        method: a train.methods.base.Method with its model in eval mode (its predict and
            predicted_classes are used; its detection threshold is its own).
        loader: batches from train.data.make_loader with input_size = method.input_size (so each
            has "K" of the input and "K_source" of the stored image).
        objects: the run's classes. stats: its pose statistics (the baseline's mean poses).
        max_images: stop after this many images. baseline: also score the mean-pose baseline.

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
        prediction = method.predict(batch["image"], batch["K"])
        K_source = batch.get("K_source", batch["K"])
        for b, ids, gt in batch_instances(batch):
            if max_images is not None and seen >= max_images:
                break
            seen += 1
            bar.update(1)
            if not ids:
                continue
            classes = [objects.index_of(i) for i in ids]
            translations = [t for _, t in gt]
            K_input = batch["K"][b]
            estimates = matched_estimates(classes, translations, prediction.detections[b], K_input.double().numpy())
            predicted = method.predicted_classes(prediction, b, K_input, translations)
            Ks = K_source[b].double().numpy()
            key = batch["key"][b]
            records += instance_records(objects, Ks, ids, gt, estimates, predicted, key)
            if baseline:
                base_records += instance_records(objects, Ks, ids, gt, [base.estimate(i) for i in ids], None, key)
        if max_images is not None and seen >= max_images:
            break
    bar.close()
    return records, base_records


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
) -> dict[str, Any]:
    """Evaluate a run's model (and the mean-pose baseline) on a dataset; print and write the tables.

    Args:
        run_dir: a folder written by `python -m train ppn` (train.loop.train_run).
        data: a dataset folder or shard URLs.
        split: the dataset split (default: "val" when the folder has one, else all shards).
        out_dir: where report.{json,csv}, baseline.{json,csv} and the per-instance records go (default RUN/eval).
        json_path: also write the model's report JSON here (and CSV beside it).
        checkpoint: "best" (falls back to "last") or "last".
        models: the BOP models folder (default: DATA/models for a dataset folder, else the one
            recorded in the run's run.json; train.run_folder.models_folder).

    Returns:
        {"report": model report, "baseline": baseline report} (train.metrics.build_report dicts).

    Raises:
        train.run_folder.RunError: no run, checkpoint or models folder, naming what is missing.
    """
    from train.metrics import build_report, format_report, write_report

    run = load_run(run_dir, device, checkpoint, models=models, data=data)
    method = run.method
    split = split if split is not None else resolve_split(data, "val")
    loader = make_loader(
        data, split=split, input_size=method.input_size, max_objects=int(run.meta["max_objects"]),
        **run.settings.loader_kwargs(train=False),
    )  # fmt: skip
    records, base_records = evaluate_model(method, loader, run.objects, run.stats, max_images, progress)
    report, baseline = build_report(records), build_report(base_records)
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "eval"
    out.mkdir(parents=True, exist_ok=True)
    write_report(report, out / "report.json", out / "report.csv")
    write_report(baseline, out / "baseline.json", out / "baseline.csv")
    write_records(records, out / "records.csv")
    write_records(base_records, out / "baseline_records.csv")
    if json_path is not None:
        write_report(report, json_path, Path(json_path).with_suffix(".csv"))
    log(f"{method.label} on {data}{f' [{split}]' if split else ''}, {len(records)} instances:")
    log(format_report(report))
    log("Constant mean-pose baseline (each class's mean training pose):")
    log(format_report(baseline))
    return {"report": report, "baseline": baseline}


RECORD_FIELDS = ("key", "class_name", "symmetric", "diameter", "add_m", "adds_m", "proj2d_px", "t_err_m", "z_err_m",
                 "rot_err_deg", "class_correct")  # fmt: skip


def write_records(records: Sequence[dict[str, Any]], path: str | Path) -> None:
    """Per-instance records as CSV (errors in metres, pixels, degrees; empty = not detected), atomically."""
    with atomic_open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RECORD_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for rec in records:
            writer.writerow({k: "" if rec.get(k) is None else rec.get(k) for k in RECORD_FIELDS})
