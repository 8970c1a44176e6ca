"""Evaluate pose predictions against a dataset: per-instance records -> train.metrics report.

Matching (the method leaves it implicit; this is ours, stated so numbers can be compared):
each ground-truth instance is matched to at most one detection of its own class, greedily by
increasing distance between the projected centres, each detection used once; an instance left
without a detection is a failure in every metric (error = inf). Errors are measured in the image
as stored (2D-Proj in its pixels, with its K), not at the network's input size.

Classification accuracy (several classes only): the class with the highest confidence at the
instance's centre cell is the predicted class.

The baseline, `MeanPoseBaseline`, predicts for every instance of a class that class's mean
training pose (mean translation, and the rotation nearest the mean rotation matrix): the score a
network must beat to have learned anything from the image.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train import metrics
from train.decode import Detection
from train.objects import ObjectSet

__all__ = [
    "MeanPoseBaseline",
    "PoseStatistics",
    "box_corners",
    "evaluate_model",
    "evaluate_run",
    "instance_records",
    "match_detections",
    "matched_estimates",
    "pose_statistics",
    "predict",
    "write_records",
]


def _project(K: np.ndarray, t: np.ndarray) -> np.ndarray:
    uvw = np.asarray(K, np.float64) @ np.asarray(t, np.float64)
    return uvw[:2] / max(uvw[2], 1e-9)


def match_detections(
    gt_classes: Sequence[int], gt_t: Sequence[np.ndarray], detections: Sequence[Detection], K: np.ndarray
) -> list[int | None]:
    """For each ground-truth instance, the index of its detection in `detections` or None (module docstring)."""
    pairs = []
    for i, (k, t) in enumerate(zip(gt_classes, gt_t, strict=True)):
        c = _project(K, t)
        for j, det in enumerate(detections):
            if det.class_index == k:
                pairs.append((float(np.linalg.norm(_project(K, det.t.double().cpu().numpy()) - c)), i, j))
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


@dataclass(frozen=True)
class PoseStatistics:
    """Training-set pose statistics per class: mean translation (metres), mean rotation, count.

    depth_ref (metres) and focal_ref (pixels, of the network input) are the reference depth and
    focal length of the PPN's depth output (train.decode).
    """

    mean_t: dict[int, list[float]]
    mean_R: dict[int, list[list[float]]]
    counts: dict[int, int]
    depth_ref: float
    focal_ref: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "mean_t": {str(k): v for k, v in self.mean_t.items()},
            "mean_R": {str(k): v for k, v in self.mean_R.items()},
            "counts": {str(k): v for k, v in self.counts.items()},
            "depth_ref": self.depth_ref,
            "focal_ref": self.focal_ref,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> PoseStatistics:
        return cls(
            mean_t={int(k): v for k, v in data["mean_t"].items()},
            mean_R={int(k): v for k, v in data["mean_R"].items()},
            counts={int(k): int(v) for k, v in data["counts"].items()},
            depth_ref=float(data["depth_ref"]),
            focal_ref=None if data.get("focal_ref") is None else float(data["focal_ref"]),
        )


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def pose_statistics(
    instances: Iterable[tuple[int, np.ndarray, np.ndarray]], focal_ref: float | None = None
) -> PoseStatistics:
    """Mean pose per class and the geometric-mean depth over (obj_id, R, t) instances.

    The mean rotation is the rotation nearest (Frobenius) the mean rotation matrix (chordal L2 mean).

    Raises:
        ValueError: no instances.
    """
    sums_t: dict[int, np.ndarray] = {}
    sums_R: dict[int, np.ndarray] = {}
    counts: dict[int, int] = {}
    log_z = []
    for obj_id, R, t in instances:
        obj_id = int(obj_id)
        sums_t[obj_id] = sums_t.get(obj_id, np.zeros(3)) + np.asarray(t, np.float64)
        sums_R[obj_id] = sums_R.get(obj_id, np.zeros((3, 3))) + np.asarray(R, np.float64)
        counts[obj_id] = counts.get(obj_id, 0) + 1
        log_z.append(math.log(max(float(t[2]), 1e-6)))
    if not counts:
        raise ValueError("pose_statistics: no instances in the training data")
    return PoseStatistics(
        mean_t={k: (sums_t[k] / n).tolist() for k, n in counts.items()},
        mean_R={k: _nearest_rotation(sums_R[k] / n).tolist() for k, n in counts.items()},
        counts=counts,
        depth_ref=float(math.exp(np.mean(log_z))),
        focal_ref=focal_ref,
    )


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


def predicted_classes_at_centres(conf: torch.Tensor, K: torch.Tensor, poses, input_size: int) -> list[int]:
    """Class index with the highest confidence at each instance's centre cell. conf: (C, S, S)."""
    from train.targets import centre_cells

    S = conf.shape[-1]
    out = []
    for _, t in poses:
        cell, _ = centre_cells(K.double(), torch.as_tensor(t), input_size, S)
        gx, gy = int(cell[0]), int(cell[1])
        out.append(int(conf[:, gy, gx].argmax()))
    return out


@torch.no_grad()
def predict(
    model: torch.nn.Module,
    images: torch.Tensor,
    K: torch.Tensor,
    stats: PoseStatistics,
    corners: torch.Tensor,
    conf_threshold: float,
    device: torch.device | str = "cpu",
) -> tuple[Any, list[list[Detection]]]:
    """One PPN pass: every cell's pose (train.decode.PPNPoses, float32 on the CPU) and each image's detections.

    Args:
        images: (B, 3, N, N) at the model's input size. K: (B, 3, 3) of the input.
        stats: the run's pose statistics (depth_ref, focal_ref). corners: (C, 8, 3) box corners, metres.
    """
    from train.decode import PPNPoses, decode_poses, detect

    size = images.shape[-1]
    poses = decode_poses(model(images.to(device)), K.to(device), size, stats.depth_ref, stats.focal_ref)
    poses = PPNPoses(*(v.float().cpu() for v in (poses.conf, poses.R, poses.t, poses.centre)))
    return poses, detect(poses, K, corners, conf_threshold)


def box_corners(objects: ObjectSet) -> torch.Tensor:
    """(C, 8, 3) float32 bounding-box corners of the run's classes, metres."""
    return torch.stack([torch.from_numpy(c.box_corners) for c in objects.classes])


@torch.no_grad()
def evaluate_model(
    model: torch.nn.Module,
    loader: Iterable[dict[str, Any]],
    objects: ObjectSet,
    stats: PoseStatistics,
    ppn_cfg: Any,
    device: torch.device | str = "cpu",
    conf_threshold: float = 0.1,
    max_images: int | None = None,
    progress: bool = True,
    baseline: bool = True,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Records of a PPN (and of the mean-pose baseline) over a loader of resized samples.

    Args:
        model: a PPN in eval mode. loader: batches from train.data with train.transforms.resize_to_input
            applied (so each has "K" of the input and "K_source" of the stored image).
        objects: the run's classes. stats: its pose statistics (depth_ref, mean poses).
        ppn_cfg: the model's PPNConfig. conf_threshold: detection threshold.
        max_images: stop after this many images. baseline: also score the mean-pose baseline.

    Returns:
        (model records, baseline records; [] when baseline is False).
    """
    from tqdm import tqdm

    corners = box_corners(objects)
    base = MeanPoseBaseline(stats)
    records: list[dict[str, Any]] = []
    base_records: list[dict[str, Any]] = []
    seen = 0
    bar = tqdm(desc="evaluate", unit="img", disable=not progress, total=max_images)
    for batch in loader:
        poses, dets = predict(model, batch["image"], batch["K"], stats, corners, conf_threshold, device)
        K_source = batch.get("K_source", batch["K"])
        for b, ids, gt in batch_instances(batch):
            if max_images is not None and seen >= max_images:
                break
            seen += 1
            bar.update(1)
            if not ids:
                continue
            classes = [objects.index_of(i) for i in ids]
            estimates = matched_estimates(classes, [t for _, t in gt], dets[b], batch["K"][b].double().numpy())
            predicted = predicted_classes_at_centres(poses.conf[b], batch["K"][b], gt, ppn_cfg.input_size)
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
) -> dict[str, Any]:
    """Evaluate a run's model (and the mean-pose baseline) on a dataset; print and write the tables.

    Args:
        run_dir: a folder written by train.loop.train_ppn. data: a dataset folder or shard URLs.
        split: the dataset split (default: "val" when the folder has one, else all shards).
        out_dir: where report.{json,csv} and baseline.{json,csv} go (default RUN/eval).
        json_path: also write the model's report JSON here.
        checkpoint: "best" (falls back to "last") or "last".

    Returns:
        {"report": model report, "baseline": baseline report} (train.metrics.build_report dicts).
    """
    from train.loop import TrainSettings, load_run, ppn_loader, resolve_split
    from train.metrics import build_report, format_report, write_report
    from train.objects import load_object_set

    model, meta = load_run(run_dir, str(device), checkpoint)
    cfg = model.config
    settings = meta["settings"]
    split = split if split is not None else resolve_split(data, "val")
    models_dir = Path(data) if Path(data).is_dir() else Path(meta["data"])
    objects = load_object_set(models_dir, meta["obj_ids"], settings["eval_points"], settings["seed"])
    stats = PoseStatistics.from_json(meta["pose_statistics"])
    loader_settings = TrainSettings(**{**settings, "num_workers": min(1, settings["num_workers"])})
    loader = ppn_loader(data, split, cfg.input_size, loader_settings, False, int(meta["max_objects"]))
    records, base_records = evaluate_model(
        model, loader, objects, stats, cfg, device, settings["conf_threshold"], max_images, progress
    )
    report, baseline = build_report(records), build_report(base_records)
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "eval"
    out.mkdir(parents=True, exist_ok=True)
    write_report(report, out / "report.json", out / "report.csv")
    write_report(baseline, out / "baseline.json", out / "baseline.csv")
    write_records(records, out / "records.csv")
    write_records(base_records, out / "baseline_records.csv")
    if json_path is not None:
        write_report(report, json_path, Path(json_path).with_suffix(".csv"))
    log(f"PPN ({cfg.name}) on {data}{f' [{split}]' if split else ''}, {len(records)} instances:")
    log(format_report(report))
    log("Constant mean-pose baseline (each class's mean training pose):")
    log(format_report(baseline))
    return {"report": report, "baseline": baseline}


RECORD_FIELDS = ("key", "class_name", "symmetric", "diameter", "add_m", "adds_m", "proj2d_px", "t_err_m", "z_err_m",
                 "rot_err_deg", "class_correct")  # fmt: skip


def write_records(records: Sequence[dict[str, Any]], path: str | Path) -> None:
    """Per-instance records as CSV (errors in metres, pixels, degrees; empty = not detected)."""
    import csv

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RECORD_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for rec in records:
            writer.writerow({k: "" if rec.get(k) is None else rec.get(k) for k in RECORD_FIELDS})
    tmp.replace(path)
