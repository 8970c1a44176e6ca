"""Evaluation diagnostics of the two-stage PPN (train.ppn.two_stage): which stage an error comes from.

`crop_diagnostics` reads the evaluation's batches (train.data.streams.make_loader at the method's input size)
and, for every ground-truth instance at least `min_crop_visib` visible (an unknown visib_fract counts
as visible) whose centre falls inside the input (it has a centre cell, train.ppn.objectness), runs the
crop network (stage 2) on two crops:

- "gt_crop": at the instance's true centre and true apparent size (f d / t_z): stage 2 alone;
- "stage1_crop": where stage 1 puts it, its decoded centre and size at the instance's centre cell
  (train.ppn.objectness.decode_grid), whatever that cell's objectness: stage 2 behind stage 1.

On each crop: the class (argmax of the class logits) and the rotation from the TRUE class's rotation
logits, R = ray_rotation(K, crop centre) @ decode(logits) as TwoStageMethod.predict makes it, against
the true rotation (geodesic degrees, and modulo the class's rotation group, train.geometry.symmetry, as
train.evaluation.evaluate measures). Depth from the stage-1 crop, both with the true class's diameter: stage 1's
own t_z = f d / s and t_z after stage 2's residual (train.ppn.two_stage.translation_from_centre,
as predict computes it with the predicted class), against the true t_z.

Per batch the crop network sees the gt crops, then the stage-1 crops, each in the batch's instance
order (row by row, slot by slot).

`plot_depth` draws the predicted against the true depth (written as RUN/eval/depth.png by
train.run.evaluate_run.evaluate_run); `summary_lines` are the lines evaluate_run prints.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train.data.batch import Batch
from train.geometry.symmetry import geodesic_deg, object_rotation_group, rotation_error_modulo
from train.ppn.crop_rotation import ray_rotation
from train.ppn.crop_spec import CropSpec, translation_from_centre
from train.ppn.objectness import decode_grid

__all__ = ["CROPS", "ROTATION_THRESHOLDS_DEG", "crop_diagnostics", "plot_depth", "summary_lines"]

CROPS = ("gt_crop", "stage1_crop")
ROTATION_THRESHOLDS_DEG = (15, 30, 45)


def _crop_outputs(method: Any, images: torch.Tensor, spec: CropSpec) -> dict[str, torch.Tensor]:
    """The crop network's outputs (float, CPU) on the crops `spec` cuts from the CPU images."""
    crops, _ = spec.cut(images, method.cfg.crop_size)
    out = method._crop_net.outputs(method._layout(crops.to(method.device)))
    return {k: v.float().cpu() for k, v in out.items()}


def _rotations(method: Any, spec: CropSpec, out: dict[str, torch.Tensor], classes: torch.Tensor) -> torch.Tensor:
    """(n, 3, 3) egocentric rotations from the given classes' rotation logits, as TwoStageMethod.predict."""
    rot_logits = out["rot_logits"][torch.arange(len(classes)), classes]
    R_allo = method._crop_net.decode(rot_logits.to(method.device)).float().cpu()
    return ray_rotation(spec.K.double(), spec.uv.double()).float() @ R_allo


@torch.no_grad()
def crop_diagnostics(method: Any, loader: Iterable[Batch], max_images: int | None = None) -> dict[str, Any]:
    """The crop diagnostics of a two-stage PPN over a loader's images (module docstring).

    Args:
        method: a train.ppn.two_stage.TwoStageMethod, its model in eval mode.
        loader: batches (train.data.batch.Batch at the method's input size: K of the input); any iterable of them.
        max_images: stop after this many images (counted as train.evaluation.evaluate.evaluate_model counts them).

    Returns:
        A JSON-able dict (no NaN): "images" read, "min_crop_visib", "n" instances, "excluded"
        ({"below_min_visib", "no_centre_cell"}: valid instances left out), "pooled" and "per_class"
        (class name -> the same, every class of the run) each {"n", "gt_crop", "stage1_crop", "depth"}
        with per crop "rotation" and "rotation_sym" ({"median_deg", "within_15_pct", "within_30_pct",
        "within_45_pct"}) and "class_accuracy_pct", and "depth" {"stage1", "residual"} each
        {"median_abs_mm", "median_rel_pct"}; a summary without instances is None. "depth_pairs_mm":
        [true t_z, t_z after the residual] per instance, millimetres.
    """
    objects = method.objects
    groups = [object_rotation_group(c) for c in objects.classes]
    min_visib = float(method.cfg.min_crop_visib)
    rows: dict[str, list] = {k: [] for k in ("class", "z_true", "z_stage1", "z_residual")}
    for crop in CROPS:
        rows[f"{crop}_rot"], rows[f"{crop}_rot_sym"], rows[f"{crop}_class"] = [], [], []
    excluded = {"below_min_visib": 0, "no_centre_cell": 0}
    seen = 0
    for batch in loader:
        if max_images is not None and seen >= max_images:
            break
        valid = batch.valid
        B = valid.shape[0]
        take = B if max_images is None else min(B, max_images - seen)
        seen += take
        counted = valid.clone()
        counted[take:] = False
        targets = method.targets(batch)  # the true centres, apparent sizes and centre cells
        visible = ~(batch.visib_fract < min_visib)  # NaN: visible
        has_cell = targets.centre_cell >= 0
        excluded["below_min_visib"] += int((counted & ~visible).sum())
        excluded["no_centre_cell"] += int((counted & visible & ~has_cell).sum())
        b, m = (counted & visible & has_cell).nonzero(as_tuple=True)
        if len(b) == 0:
            continue
        classes, diameters = method._classes(batch)
        cls, diam = classes[b, m], diameters[b, m]
        images = batch.image
        K = batch.K.float()
        grid_out = method.model(method._layout(images.to(method.device)))["grid"]
        grid = decode_grid(grid_out.float().cpu(), method.input_size)
        S = grid.score.shape[-1]
        cell = targets.centre_cell[b, m]
        s1_uv, s1_size = grid.centre.reshape(B, S * S, 2)[b, cell], grid.size.reshape(B, S * S)[b, cell]
        specs = {
            "gt_crop": CropSpec(b, K[b], targets.uv[b, m], targets.size[b, m]),
            "stage1_crop": CropSpec(b, K[b], s1_uv, s1_size),
        }
        R_true = batch.R[b, m].double().numpy()
        outputs = {}
        for crop, spec in specs.items():
            out = outputs[crop] = _crop_outputs(method, images, spec)
            R = _rotations(method, spec, out, cls).double().numpy()
            rows[f"{crop}_rot"] += np.atleast_1d(geodesic_deg(R, R_true)).tolist()
            rows[f"{crop}_rot_sym"] += [
                rotation_error_modulo(R[i], R_true[i], groups[int(k)]) for i, k in enumerate(cls)
            ]
            rows[f"{crop}_class"] += (out["class_logits"].argmax(dim=1) == cls).tolist()
        spec = specs["stage1_crop"]
        uv, size = spec.apply_residual(outputs["stage1_crop"]["residual"])
        rows["z_residual"] += translation_from_centre(spec.K, uv, size, diam)[:, 2].tolist()
        rows["z_stage1"] += translation_from_centre(spec.K, spec.uv, spec.size, diam)[:, 2].tolist()
        rows["z_true"] += batch.t[b, m, 2].double().tolist()
        rows["class"] += cls.tolist()
    arrays = {k: np.asarray(v, np.float64) for k, v in rows.items()}
    classes_all = arrays["class"].astype(np.int64)
    return {
        "images": seen,
        "min_crop_visib": min_visib,
        "n": len(classes_all),
        "excluded": excluded,
        "pooled": _summary(arrays, np.ones(len(classes_all), bool)),
        "per_class": {c.name: _summary(arrays, classes_all == k) for k, c in enumerate(objects.classes)},
        "depth_pairs_mm": [
            [round(1000 * t, 3), round(1000 * p, 3)] for t, p in zip(rows["z_true"], rows["z_residual"], strict=True)
        ],
    }


def _rotation_summary(errors: np.ndarray) -> dict[str, float] | None:
    if len(errors) == 0:
        return None
    out = {"median_deg": float(np.median(errors))}
    for t in ROTATION_THRESHOLDS_DEG:
        out[f"within_{t}_pct"] = float(100 * np.mean(errors < t))
    return out


def _depth_summary(pred: np.ndarray, true: np.ndarray) -> dict[str, float] | None:
    if len(true) == 0:
        return None
    err = np.abs(pred - true)
    return {"median_abs_mm": float(1000 * np.median(err)), "median_rel_pct": float(100 * np.median(err / true))}


def _summary(a: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, Any]:
    n = int(mask.sum())
    out: dict[str, Any] = {"n": n}
    for crop in CROPS:
        out[crop] = {
            "rotation": _rotation_summary(a[f"{crop}_rot"][mask]),
            "rotation_sym": _rotation_summary(a[f"{crop}_rot_sym"][mask]),
            "class_accuracy_pct": float(100 * a[f"{crop}_class"][mask].mean()) if n else None,
        }
    true = a["z_true"][mask]
    out["depth"] = {
        "stage1": _depth_summary(a["z_stage1"][mask], true),
        "residual": _depth_summary(a["z_residual"][mask], true),
    }
    return out


def summary_lines(diagnostics: dict[str, Any]) -> list[str]:
    """Three lines for the console: rotation medians on both crops, class accuracies, depth errors."""
    p = diagnostics["pooled"]
    head = f"two-stage crops, {diagnostics['n']} instances >= {100 * diagnostics['min_crop_visib']:.0f}% visible"
    if not p["n"]:
        return [f"{head}: none"]

    def rot(crop: str) -> str:
        r, s = p[crop]["rotation"], p[crop]["rotation_sym"]
        return f"{r['median_deg']:.1f} deg (mod symmetry {s['median_deg']:.1f})"

    def depth(key: str) -> str:
        d = p["depth"][key]
        return f"{d['median_abs_mm']:.1f} mm ({d['median_rel_pct']:.1f}%)"

    return [
        f"{head}: rotation median on gt crops {rot('gt_crop')}, on stage-1 crops {rot('stage1_crop')}",
        f"  class accuracy: gt crops {p['gt_crop']['class_accuracy_pct']:.1f}%, "
        f"stage-1 crops {p['stage1_crop']['class_accuracy_pct']:.1f}%",
        f"  depth median |error|: stage 1 f d / s {depth('stage1')}, after the crop residual {depth('residual')}",
    ]


def plot_depth(
    pairs: Sequence[Sequence[float]],
    out_png: str | Path,
    size: tuple[int, int] = (560, 560),
    title: str = "depth: after the crop residual against the truth",
) -> Path:
    """Scatter of predicted (y) against true (x) depth, millimetres, with the identity line; returns the path."""
    from PIL import Image, ImageDraw

    from synthgen.core.files import write_image_atomic
    from synthgen.core.fonts import load_font

    W, H = size
    img = Image.new("RGB", (W, H), "white")
    draw = ImageDraw.Draw(img)
    font = load_font(13)
    left, right, top, bottom = 64, W - 20, 34, H - 48
    draw.text((10, 8), f"{title} (n = {len(pairs)})", fill="black", font=font)
    finite = [(float(t), float(p)) for t, p in pairs if np.isfinite(t) and np.isfinite(p)]
    trues = [t for t, _ in finite]
    # the axes span the true depths and the predictions up to twice as far either way from them
    values = trues + [min(max(p, 0.5 * min(trues)), 2 * max(trues)) for _, p in finite] if finite else []
    lo, hi = (min(values), max(values)) if values else (0.0, 1000.0)
    pad = max(0.05 * (hi - lo), 1.0)
    lo, hi = lo - pad, hi + pad

    def x_of(v: float) -> float:
        return left + (right - left) * (v - lo) / (hi - lo)

    def y_of(v: float) -> float:
        return bottom - (bottom - top) * (v - lo) / (hi - lo)

    draw.rectangle([left, top, right, bottom], outline=(120, 120, 120))
    draw.line([(x_of(lo), y_of(lo)), (x_of(hi), y_of(hi))], fill=(150, 150, 150), width=1)  # identity
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        v = lo + frac * (hi - lo)
        draw.text((x_of(v) - 14, bottom + 6), f"{v:.0f}", fill=(90, 90, 90), font=font)
        draw.text((8, y_of(v) - 7), f"{v:.0f}", fill=(90, 90, 90), font=font)
    draw.text(((left + right) // 2 - 50, H - 22), "true depth (mm)", fill="black", font=font)
    draw.text((left + 6, top + 6), "predicted depth (mm)", fill="black", font=font)
    for t, p in finite:
        x, y = x_of(t), y_of(min(max(p, lo), hi))  # a wild prediction sits on the frame
        draw.ellipse([x - 2.5, y - 2.5, x + 2.5, y + 2.5], fill=(31, 119, 180))
    out_png = Path(out_png)
    write_image_atomic(out_png, img)
    return out_png
