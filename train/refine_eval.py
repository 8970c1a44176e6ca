"""Scoring a MARN run: every metric after each refinement iteration 0..K, from perturbed ground truth.

`python -m train eval --run MARN_RUN --data DIR --refine K`: the dataset's instances (at least the
run's min_visib visible) start from their true pose perturbed as in training (the run's ranges,
train.refine_samples; the draws are seeded, so every evaluation of a dataset starts from the same
poses), MARN refines each K times (train.refiner.refine), and each iteration's poses are scored
like any estimate (train.evaluate.instance_records, train.metrics.build_report): iteration 0 is
the perturbed input, the baseline every later row must beat.

Written to RUN/eval/ (or out_dir): refine_report.json ({"iterations": [report per iteration],
"fps": ...}), refine_tables.md (the overall table by iteration and the per-class table of the
last), and the frames per second of the refinement (crops, renders and MARN; per image).
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from synthgen.core.files import write_text_atomic
from train.data import make_loader
from train.evaluate import instance_records
from train.loop import method_loader_kwargs
from train.metrics import build_report
from train.refine_samples import process_renderer
from train.run_folder import RunError, load_run, resolve_split

__all__ = ["evaluate_refinement_run", "format_iterations", "refine_records"]

ITERATION_COLUMNS = (
    ("add_s_10pct", "ADD(-S) < 10% d"),
    ("add_s_2cm", "ADD(-S) < 2 cm"),
    ("add_s_auc", "ADD(-S) AUC"),
    ("proj2d_5px", "2D-Proj < 5 px"),
    ("rot_median_deg", "median rot (deg)"),
)


def refine_records(
    method: Any,
    loader: Any,
    iterations: int,
    render_many: Callable[..., Any],
    max_images: int | None = None,
    progress: bool = True,
) -> tuple[list[list[dict[str, Any]]], float, int]:
    """Per iteration 0..K the records of every refined instance, the refinement's seconds and the images.

    Args:
        method: a train.methods.marn.MARNMethod, its model in eval mode.
        loader: batches with its sample hook's ref_* rows (perturbed poses).
        iterations: K. render_many: a crop renderer's render_many. max_images: stop after this many.
    """
    from tqdm import tqdm

    per_iteration: list[list[dict[str, Any]]] = [[] for _ in range(iterations + 1)]
    seconds, seen = 0.0, 0
    bar = tqdm(desc=f"refine x{iterations}", unit="img", disable=not progress, total=max_images)
    for batch in loader:
        n_images = len(batch["key"])
        if max_images is not None:
            keep = min(n_images, max_images - seen)
            batch = {k: v[:keep] for k, v in batch.items()}
            n_images = keep
        rows = method.rows(batch)
        start = time.perf_counter()
        poses = method.refine(
            batch["image"], rows["image_index"].cpu(), rows["K"].cpu(), rows["ref_class"].cpu(),
            rows["ref_R0"].cpu(), rows["ref_t0"].cpu(), iterations, render_many,
        )  # fmt: skip
        seconds += time.perf_counter() - start
        for j in range(len(rows["ref_class"])):
            b = int(rows["image_index"][j])
            obj_id = method.objects.obj_ids[int(rows["ref_class"][j])]
            gt = [(rows["ref_R"][j].double().cpu().numpy(), rows["ref_t"][j].double().cpu().numpy())]
            K = batch["K"][b].double().numpy()
            for k, (R_k, t_k) in enumerate(poses):
                estimate = (R_k[j].double().numpy(), t_k[j].double().numpy())
                per_iteration[k] += instance_records(method.objects, K, [obj_id], gt, [estimate], None, batch["key"][b])
        seen += n_images
        bar.update(n_images)
        if max_images is not None and seen >= max_images:
            break
    bar.close()
    return per_iteration, seconds, seen


def format_iterations(reports: Sequence[dict[str, Any]], label: str) -> str:
    """A markdown table: one row per iteration, the class-mean metrics and the median ADD(-S) error."""
    head = "| iteration | " + " | ".join(name for _, name in ITERATION_COLUMNS) + " | instances |"
    lines = [f"{label}", "", head, "|" + " ---: |" * (len(ITERATION_COLUMNS) + 2)]
    for k, report in enumerate(reports):
        row = report["overall"]["class_mean"]
        cells = ["-" if row.get(key) is None else f"{row[key]:.1f}" for key, _ in ITERATION_COLUMNS]
        lines.append(f"| {k} | " + " | ".join(cells) + f" | {row['n']} |")
    return "\n".join(lines)


def _per_class(report: dict[str, Any]) -> str:
    lines = ["| class | ADD(-S) < 10% d | ADD(-S) AUC | 2D-Proj < 5 px | n |", "| --- | ---: | ---: | ---: | ---: |"]
    for row in report["per_class"]:
        lines.append(
            f"| {row['class_name']} | {row['add_s_10pct']:.1f} | {row['add_s_auc']:.1f} | {row['proj2d_5px']:.1f} "
            f"| {row['n']} |"
        )
    return "\n".join(lines)


def evaluate_refinement_run(
    run_dir: str | Path,
    data: str,
    iterations: int,
    split: str | None = None,
    out_dir: str | Path | None = None,
    device: str | torch.device = "cpu",
    checkpoint: str = "best",
    max_images: int | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    models: str | Path | None = None,
) -> dict[str, Any]:
    """Refine a dataset's perturbed ground truth with a MARN run K times; print and write the tables.

    Returns:
        {"iterations": [build_report per iteration 0..K], "fps": images per second of the
        refinement, "images": the images scored}.

    Raises:
        train.run_folder.RunError: not a MARN run, K < 0, or what load_run raises.
    """
    if iterations < 0:
        raise RunError(f"--refine {iterations}: give the number of refinement iterations, K >= 0")
    run = load_run(run_dir, device, checkpoint, models=models, data=data)
    method = run.method
    if method.name != "marn":
        raise RunError(
            f"{run_dir}: --refine scores a MARN run on perturbed ground truth; this run is {method.name!r} "
            "(train one with `python -m train marn`)"
        )
    split = split if split is not None else resolve_split(data, "val")
    loader = make_loader(
        data, split=split, max_objects=int(run.meta["max_objects"]),
        **method_loader_kwargs(method, run.settings, train=False),
    )  # fmt: skip
    renderer = process_renderer(None, method.options.spp)
    per_iteration, seconds, images = refine_records(
        method, loader, iterations, renderer.render_many, max_images, progress
    )
    if not per_iteration[0]:
        raise RunError(f"{data} [{split}]: no instance at least {method.options.min_visib} visible to refine")
    reports = [build_report(records) for records in per_iteration]
    fps = images / seconds if seconds > 0 else float("nan")
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "eval"
    out.mkdir(parents=True, exist_ok=True)
    dataset = Path(str(data).rstrip("/")).name or str(data)
    errors = [statistics.median(r["add_m"] * 1000 for r in recs) for recs in per_iteration]
    table = format_iterations(
        reports, f"{method.label} on {dataset} [{split}]: perturbed ground truth refined {iterations} times "
        f"({images} images, {len(per_iteration[0])} instances; renderer {renderer.variant})",
    )  # fmt: skip
    medians = "median ADD (mm) by iteration: " + ", ".join(f"{e:.1f}" for e in errors)
    speed = f"refinement: {fps:.2f} images/s, {iterations} iterations ({device}; crops, renders and MARN)"
    text = f"{table}\n\n{medians}\n{speed}\n\nPer class after iteration {iterations}:\n\n{_per_class(reports[-1])}\n"
    write_text_atomic(out / "refine_tables.md", text)
    result = {"iterations": reports, "fps": fps, "images": images, "median_add_mm": errors}
    write_text_atomic(out / "refine_report.json", json.dumps(result, indent=1, default=str))
    log(text)
    return result
