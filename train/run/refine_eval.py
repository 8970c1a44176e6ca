"""Scoring a MARN run: every metric after each refinement iteration 0..K, from perturbed ground truth.

`python -m train eval --run MARN_RUN --data DIR --refine K`: the dataset's instances (at least the
run's min_visib visible) start from their true pose perturbed as in training (the run's ranges,
train.marn.refine_samples; the draws are seeded, so every evaluation of a dataset starts from the same
poses), MARN refines each K times (train.marn.refiner.refine), and each iteration's poses are scored
like any estimate (train.evaluation.evaluate.instance_records, train.evaluation.metrics.build_report): iteration 0 is
the perturbed input, the baseline every later row must beat.

Written to RUN/eval/ (or out_dir): refine_report.json ({"iterations": [{"iteration": k, **report}
per iteration 0..K], "refine_iterations": K, "fps": ...}; train.evaluation.metrics.write_iteration_reports) with
refine_report.csv beside it (write_report's rows of every iteration, led by an iteration column),
refine_tables.md (the overall table by iteration and the per-class table of the last), and the
frames per second of the refinement (crops, renders and MARN; per image). `--json FILE` writes the
same JSON (and CSV beside it) there too.

`--bop-results FILE.csv` (both commands) writes the poses after the last iteration, K, as BOP
challenge results (train.evaluation.evaluate.write_bop_results; one method per file, so one iteration: the
refined run's answer). Here each row is a refined ground-truth instance (score 1: the instances are
given, not detected) and time is the refinement's seconds per image of its batch.

`python -m train eval --run PPN_RUN --marn MARN_RUN --data DIR --refine K` (`evaluate_detections_refined`)
refines PPN's own detections instead: PPN reads the resized input as always, MARN the image as
stored (a second loader over the same samples in the same order, so its crops keep the stored
resolution and square pixels). Every detection is refined; each ground-truth instance keeps the
detection PPN's matching gave it at iteration 0 (train.evaluation.matching.match_detections), so iteration k
scores the same detections after k steps. Frames per second are measured for PPN alone and for
PPN + K iterations. Written to PPN_RUN/eval/refined/ (or out_dir), the same files, with
refined_predictions.png: the first images with the true boxes and each iteration's. Its BOP results
are every detection (after PPN's threshold and NMS) after K iterations, score = PPN's confidence,
time = PPN's and the refinement's seconds per image of its batch.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.files import write_text_atomic
from train.data.batch import Batch
from train.data.streams import make_loader
from train.evaluation.evaluate import bop_result_rows, instance_records, write_bop_results
from train.evaluation.matching import match_detections
from train.evaluation.metrics import build_report, write_iteration_reports
from train.marn.refine_samples import process_renderer
from train.method import Detection
from train.run.jobs import EvalJob
from train.run.loop import method_loader_kwargs
from train.run.run_folder import RunError, load_run, resolve_split

__all__ = [
    "detection_records",
    "draw_refinement_sheet",
    "evaluate_detections_refined",
    "evaluate_refinement_run",
    "format_iterations",
    "refine_records",
]

SHEET_IMAGES = 8  # images on the refinement sheet
SHEET_COLUMNS = 4
TILE_WIDTH = 320

ITERATION_COLUMNS = (
    ("add_s_10pct", "ADD(-S) < 10% d"),
    ("add_s_2cm", "ADD(-S) < 2 cm"),
    ("add_s_auc", "ADD(-S) AUC"),
    ("proj2d_5px", "2D-Proj < 5 px"),
    ("rot_median_deg", "median rot (deg)"),
)


def refine_records(
    method: Any,
    loader: Iterable[Batch],
    iterations: int,
    render_many: Callable[..., Any],
    max_images: int | None = None,
    progress: bool = True,
    bop_results: list[dict[str, Any]] | None = None,
) -> tuple[list[list[dict[str, Any]]], float, int]:
    """Per iteration 0..K the records of every refined instance, the refinement's seconds and the images.

    Args:
        method: a train.marn.method.MARNMethod, its model in eval mode.
        loader: batches (train.data.batch.Batch) with its sample hook's crops (perturbed poses, Batch.extras).
        iterations: K. render_many: a crop renderer's render_many. max_images: stop after this many.
        bop_results: when a list, each refined instance's pose after iteration K is appended to it as
            a BOP result (train.evaluation.evaluate.bop_result_rows; score 1, time = the batch's refinement
            seconds per image).
    """
    from tqdm import tqdm

    per_iteration: list[list[dict[str, Any]]] = [[] for _ in range(iterations + 1)]
    seconds, seen = 0.0, 0
    bar = tqdm(desc=f"refine x{iterations}", unit="img", disable=not progress, total=max_images)
    for batch in loader:
        n_images = len(batch.key)
        if max_images is not None:
            keep = min(n_images, max_images - seen)
            batch = batch.head(keep)
            n_images = keep
        rows = method.rows(batch)
        start = time.perf_counter()
        # the sample hook already cut and rendered the crops at the perturbed poses: iteration 1's input
        poses = method.refine(
            batch.image, rows.image_index.cpu(), rows.K.cpu(), rows.classes.cpu(),
            rows.R0.cpu(), rows.t0.cpu(), iterations, render_many, first=rows.crops,
        )  # fmt: skip
        batch_seconds = time.perf_counter() - start
        seconds += batch_seconds
        for j in range(len(rows)):
            b = int(rows.image_index[j])
            obj_id = method.objects.obj_ids[int(rows.classes[j])]
            gt = [(rows.R[j].double().cpu().numpy(), rows.t[j].double().cpu().numpy())]
            K = batch.K[b].double().numpy()
            for k, (R_k, t_k) in enumerate(poses):
                estimate = (R_k[j].double().numpy(), t_k[j].double().numpy())
                per_iteration[k] += instance_records(method.objects, K, [obj_id], gt, [estimate], None, batch.key[b])
            if bop_results is not None:
                R_K, t_K = poses[-1]
                final = Detection(int(rows.classes[j]), 1.0, R_K[j], t_K[j], (0, 0))
                per_image_s = batch_seconds / max(n_images, 1)
                bop_results += bop_result_rows(batch.key[b], [final], method.objects, per_image_s)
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


def _finite(value: float) -> float | None:
    """A rate for the JSON report: None where it is NaN or infinite (nothing timed)."""
    return value if math.isfinite(value) else None


def _write_outputs(
    reports: Sequence[dict[str, Any]],
    extra: dict[str, Any],
    out: Path,
    job: EvalJob,
    bop_rows: list[dict[str, Any]] | None,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """refine_report.{json,csv} in `out`, the same at --json (job.json_path; CSV beside it), and the BOP results CSV."""
    json_path, bop_results = job.json_path, job.bop_results
    document = write_iteration_reports(reports, out / "refine_report.json", out / "refine_report.csv", extra)
    if json_path is not None:
        write_iteration_reports(reports, json_path, Path(json_path).with_suffix(".csv"), extra)
        log(f"report by iteration -> {json_path} (and {Path(json_path).with_suffix('.csv')})")
    if bop_results is not None:
        write_bop_results(bop_rows or [], bop_results)
        log(f"BOP results after iteration {extra['refine_iterations']}: {len(bop_rows or [])} poses -> {bop_results}")
    return document


def evaluate_refinement_run(
    run_dir: str | Path,
    iterations: int,
    job: EvalJob,
    *,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Refine a dataset's perturbed ground truth with a MARN run K times; print and write the tables.

    Args:
        run_dir: a MARN run. iterations: K.
        job: the dataset, split, device, checkpoint, models folder and image cap (train.run.jobs.EvalJob);
            job.out_dir (default RUN/eval) gets the tables, job.json_path also the report by iteration
            (refine_report.json's content; CSV beside it), job.bop_results also the poses after
            iteration K as a BOP challenge results CSV (module docstring).
        progress: show a progress bar. log: where the tables go.

    Returns:
        refine_report.json's content: {"iterations": [{"iteration": k, **build_report} per iteration
        0..K], "refine_iterations": K, "fps": images per second of the refinement (None when
        untimed), "images": the images scored, "median_add_mm": per iteration}.

    Raises:
        train.run.run_folder.RunError: not a MARN run, K < 0, or what load_run raises.
    """
    if iterations < 0:
        raise RunError(f"--refine {iterations}: give the number of refinement iterations, K >= 0")
    run = load_run(run_dir, job.device, job.checkpoint, models=job.models, data=job.data)
    method = run.method
    if method.name != "marn":
        raise RunError(
            f"{run_dir}: --refine scores a MARN run on perturbed ground truth; this run is {method.name!r} "
            "(train one with `python -m train marn`)"
        )
    split = job.split if job.split is not None else resolve_split(job.data, "val")
    kwargs = method_loader_kwargs(method, run.settings, False, int(run.meta["max_objects"]))
    loader = make_loader(job.data, split=split, **{**kwargs, "on_error": job.on_error})
    renderer = process_renderer(None, method.options.spp)
    bop_rows: list[dict[str, Any]] | None = [] if job.bop_results is not None else None
    per_iteration, seconds, images = refine_records(
        method, loader, iterations, renderer.render_many, job.max_images, progress, bop_results=bop_rows
    )
    if not per_iteration[0]:
        raise RunError(f"{job.data} [{split}]: no instance at least {method.options.min_visib} visible to refine")
    reports = [build_report(records) for records in per_iteration]
    fps = images / seconds if seconds > 0 else float("nan")
    out = Path(job.out_dir) if job.out_dir is not None else Path(run_dir) / "eval"
    out.mkdir(parents=True, exist_ok=True)
    errors = [statistics.median(r["add_m"] * 1000 for r in recs) for recs in per_iteration]
    table = format_iterations(
        reports, f"{method.label} on {_dataset_name(job.data)} [{split}]: perturbed ground truth refined "
        f"{iterations} times ({images} images, {len(per_iteration[0])} instances; renderer {renderer.variant})",
    )  # fmt: skip
    medians = "median ADD (mm) by iteration: " + ", ".join(f"{e:.1f}" for e in errors)
    speed = f"refinement: {fps:.2f} images/s, {iterations} iterations ({job.device}; crops, renders and MARN)"
    text = f"{table}\n\n{medians}\n{speed}\n\nPer class after iteration {iterations}:\n\n{_per_class(reports[-1])}\n"
    write_text_atomic(out / "refine_tables.md", text)
    extra = {"refine_iterations": iterations, "fps": _finite(fps), "images": images, "median_add_mm": errors}
    result = _write_outputs(reports, extra, out, job, bop_rows, log)
    log(text)
    return result


def _dataset_name(data: str) -> str:
    """How tables name a dataset: its folder's name (or the URLs as given)."""
    return Path(str(data).rstrip("/")).name or str(data)


def detection_records(
    ppn: Any,
    marn: Any,
    loaders: tuple[Iterable[Batch], Iterable[Batch]],
    iterations: int,
    render_many: Callable[..., Any],
    max_images: int | None = None,
    progress: bool = True,
    sheet: list[dict[str, Any]] | None = None,
    sheet_images: int = SHEET_IMAGES,
    bop_results: list[dict[str, Any]] | None = None,
) -> tuple[list[list[dict[str, Any]]], dict[str, float], int]:
    """Per iteration 0..K the records of every ground-truth instance (None pose when undetected).

    Args:
        ppn: a detecting method (train.ppn.method.PPNMethod). marn: a train.marn.method.MARNMethod.
        loaders: (PPN's loader at its input size, a loader of the same samples as stored), same order.
        iterations: K. render_many: a crop renderer's. max_images: stop after this many.
        sheet: when a list, the first `sheet_images` images are appended to it for `draw_refinement_sheet`
            ({"key", "image" (H, W, 3) uint8, "K", "gt": [(obj_id, R, t)], "estimates": per iteration
            [(obj_id, R, t)] of the matched detections}).
        bop_results: when a list, every image's detections after iteration K are appended to it as
            BOP results (train.evaluation.evaluate.bop_result_rows; time = the batch's PPN and refinement seconds
            per image), images without ground truth included.

    Returns:
        (records per iteration, {"ppn_s": seconds in PPN, "refine_s": seconds refining}, images).
    """
    from tqdm import tqdm

    per_iteration: list[list[dict[str, Any]]] = [[] for _ in range(iterations + 1)]
    seconds = {"ppn_s": 0.0, "refine_s": 0.0}
    seen = 0
    bar = tqdm(desc=f"PPN + MARN x{iterations}", unit="img", disable=not progress, total=max_images)
    for small, full in zip(*loaders, strict=False):
        if small.key != full.key:
            raise RunError(f"the two loaders disagree on the samples: {small.key[:2]} vs {full.key[:2]}")
        start = time.perf_counter()
        prediction = ppn.predict(small.image, small.K)
        ppn_s = time.perf_counter() - start
        start = time.perf_counter()
        refined = marn.refine_detections(full.image, full.K, prediction.detections, iterations, render_many)
        refine_s = time.perf_counter() - start
        seconds["ppn_s"] += ppn_s
        seconds["refine_s"] += refine_s
        seconds_per_image = (ppn_s + refine_s) / max(len(small.key), 1)
        for b, ids, gt in small.instances():
            if max_images is not None and seen >= max_images:
                break
            seen += 1
            bar.update(1)
            if bop_results is not None:
                bop_results += bop_result_rows(small.key[b], refined[-1][b], ppn.objects, seconds_per_image)
            if not ids:
                continue
            classes = [ppn.objects.index_of(i) for i in ids]
            match = match_detections(classes, [t for _, t in gt], prediction.detections[b], small.K[b].double().numpy())
            K = full.K[b].double().numpy()
            if sheet is not None and len(sheet) < sheet_images:
                sheet.append(_sheet_item(full, b, ids, gt, match, [dets[b] for dets in refined]))
            for k in range(iterations + 1):
                estimates = [
                    None if m is None else (refined[k][b][m].R.double().numpy(), refined[k][b][m].t.double().numpy())
                    for m in match
                ]
                per_iteration[k] += instance_records(ppn.objects, K, ids, gt, estimates, None, small.key[b])
        if max_images is not None and seen >= max_images:
            break
    bar.close()
    return per_iteration, seconds, seen


def _sheet_item(
    full: Batch,
    b: int,
    ids: list[int],
    gt: list[tuple[np.ndarray, np.ndarray]],
    match: list[int | None],
    per_iteration: list[list[Detection]],
) -> dict[str, Any]:
    """Image b of the stored batch with its truth and, per iteration, its matched detections' poses."""
    image = (full.image[b].permute(1, 2, 0).numpy() * 255).round().clip(0, 255).astype(np.uint8)
    estimates = [
        [(ids[i], dets[m].R.double().numpy(), dets[m].t.double().numpy()) for i, m in enumerate(match) if m is not None]
        for dets in per_iteration
    ]
    return {"key": full.key[b], "image": image, "K": full.K[b].double().numpy(),
            "gt": [(ids[i], R, t) for i, (R, t) in enumerate(gt)], "estimates": estimates}  # fmt: skip


def draw_refinement_sheet(items: Sequence[dict[str, Any]], objects: Any, out_png: str | Path, title: str) -> Path:
    """The images of `detection_records(sheet=...)` with the true box (red) and each iteration's (PPN's in
    cyan, then from blue to yellow for the refinements), in tiles of TILE_WIDTH pixels."""
    from PIL import Image, ImageDraw

    from synthgen.core.files import write_image_atomic
    from synthgen.core.fonts import load_font
    from synthgen.core.geometry import BOX_EDGES, project_segments, transform_points

    if not items:
        raise ValueError("draw_refinement_sheet: no images")
    font = load_font(12)
    n_iter = len(items[0]["estimates"])
    colours = [(0, 230, 230)] + [
        (int(60 + 195 * k / max(n_iter - 1, 1)), int(90 + 140 * k / max(n_iter - 1, 1)), int(255 * (1 - k / n_iter)))
        for k in range(1, n_iter)
    ]
    tiles = []
    for item in items:
        image = item["image"]
        scale = TILE_WIDTH / image.shape[1]
        size = (TILE_WIDTH, round(image.shape[0] * scale))
        tile = Image.fromarray(image).resize(size, Image.Resampling.BILINEAR)
        draw = ImageDraw.Draw(tile)
        boxes = [((230, 40, 40), 2, item["gt"])] + [(colours[k], 1, e) for k, e in enumerate(item["estimates"])]
        for colour, width, poses in boxes:
            for obj_id, R, t in poses:
                cam = transform_points(objects.classes[objects.index_of(obj_id)].box_corners, R, t)
                for a, c in (seg for seg in project_segments(cam, BOX_EDGES, item["K"], scale, size) if seg):
                    draw.line([a, c], fill=colour, width=width)
        draw.text((4, 2), item["key"], fill="white", font=font)
        tiles.append(tile)
    columns = min(SHEET_COLUMNS, len(tiles))
    tw, th = tiles[0].size
    rows = (len(tiles) + columns - 1) // columns
    sheet = Image.new("RGB", (tw * columns, th * rows + 20), (20, 20, 20))
    for i, tile in enumerate(tiles):
        sheet.paste(tile, ((i % columns) * tw, (i // columns) * th + 20))
    legend = f"{title}: red = truth, cyan = PPN, then iterations 1..{n_iter - 1} from blue to yellow"
    ImageDraw.Draw(sheet).text((4, 3), legend, fill="white", font=font)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    write_image_atomic(out_png, sheet)
    return out_png


def evaluate_detections_refined(
    ppn_run: str | Path,
    marn_run: str | Path,
    iterations: int,
    job: EvalJob,
    *,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """PPN's detections refined K times by a MARN run (module docstring); print and write the tables.

    Args:
        ppn_run: a detecting run (ppn). marn_run: a MARN run of the same classes. iterations: K.
        job: as evaluate_refinement_run's (both runs read job.checkpoint); job.out_dir defaults to
            PPN_RUN/eval/refined, job.bop_results gets every detection after iteration K.
        progress: show a progress bar. log: where the tables go.

    Returns:
        refine_report.json's content: {"iterations": [{"iteration": k, **build_report} per iteration
        0..K], "refine_iterations": K, "fps_ppn", "fps_ppn_marn" (None when untimed), "images"}.

    Raises:
        train.run.run_folder.RunError: the runs are not a PPN and a MARN run of the same classes, K < 0.
    """
    if iterations < 0:
        raise RunError(f"--refine {iterations}: give the number of refinement iterations, K >= 0")
    ppn_loaded, marn_loaded = (
        load_run(run, job.device, job.checkpoint, models=job.models, data=job.data) for run in (ppn_run, marn_run)
    )
    ppn, marn = ppn_loaded.method, marn_loaded.method
    _check_ppn_and_marn(ppn, marn, ppn_run, marn_run)
    split = job.split if job.split is not None else resolve_split(job.data, "val")
    kwargs = ppn_loaded.settings.loader_kwargs(False, int(ppn_loaded.meta["max_objects"]))
    kwargs = {**kwargs, "num_workers": 0, "on_error": job.on_error}
    loaders = (
        make_loader(job.data, split=split, input_size=ppn.input_size, **kwargs),
        make_loader(job.data, split=split, input_size=None, **kwargs),
    )
    renderer = process_renderer(None, marn.options.spp)
    items: list[dict[str, Any]] = []
    bop_rows: list[dict[str, Any]] | None = [] if job.bop_results is not None else None
    per_iteration, seconds, images = detection_records(
        ppn, marn, loaders, iterations, renderer.render_many, job.max_images, progress, sheet=items,
        bop_results=bop_rows,
    )  # fmt: skip
    if not per_iteration[0]:
        raise RunError(f"{job.data} [{split}]: no ground-truth instance to score")
    reports = [build_report(records) for records in per_iteration]
    fps_ppn = images / seconds["ppn_s"] if seconds["ppn_s"] > 0 else float("nan")
    total = seconds["ppn_s"] + seconds["refine_s"]
    fps_both = images / total if total > 0 else float("nan")
    out = Path(job.out_dir) if job.out_dir is not None else Path(ppn_run) / "eval" / "refined"
    out.mkdir(parents=True, exist_ok=True)
    table = format_iterations(
        reports, f"{ppn.label} + {marn.label} on {_dataset_name(job.data)} [{split}]: PPN's detections refined "
        f"{iterations} times ({images} images, {len(per_iteration[0])} instances; iteration 0 = PPN alone)",
    )  # fmt: skip
    speed = (
        f"frames per second ({job.device}): PPN alone {fps_ppn:.2f}, PPN + {iterations} MARN iterations "
        f"{fps_both:.2f} (renderer {renderer.variant})"
    )
    text = (
        f"{table}\n\n{_basin(per_iteration[0], marn)}\n{speed}\n\nPer class after iteration {iterations}:\n\n"
        f"{_per_class(reports[-1])}\n"
    )
    write_text_atomic(out / "refine_tables.md", text)
    sheet = draw_refinement_sheet(items, ppn.objects, out / "refined_predictions.png", f"{ppn.label} + {marn.label}")
    log(f"each iteration's boxes drawn in {sheet}")
    extra = {"refine_iterations": iterations, "fps_ppn": _finite(fps_ppn), "fps_ppn_marn": _finite(fps_both),
             "images": images}  # fmt: skip
    result = _write_outputs(reports, extra, out, job, bop_rows, log)
    log(text)
    return result


def _check_ppn_and_marn(ppn: Any, marn: Any, ppn_run: str | Path, marn_run: str | Path) -> None:
    """RunError unless `ppn` detects and `marn` is a MARN of the same classes."""
    if not ppn.detects or marn.name != "marn":
        raise RunError(
            f"--run {ppn_run} ({ppn.name}) --marn {marn_run} ({marn.name}): give a detecting run (ppn) and a MARN run"
        )
    if ppn.objects.obj_ids != marn.objects.obj_ids:
        raise RunError(
            f"--marn {marn_run}: trained on obj_ids {marn.objects.obj_ids}, the PPN run on {ppn.objects.obj_ids}; "
            "train MARN on the same classes"
        )


def _basin(records: Sequence[dict[str, Any]], marn: Any) -> str:
    """The line on PPN's rotation errors and how many fall within MARN's training range (iteration 0's records)."""
    rot = [r["rotation_error_deg"] for r in records if r["add_m"] is not None]
    reach = marn.options.rotation_deg[1]
    inside = 100 * sum(e <= reach for e in rot) / max(len(rot), 1)
    if not rot:
        return "PPN detected nothing"
    return (
        f"PPN's rotation errors: median {statistics.median(rot):.1f} deg, {inside:.1f}% within MARN's "
        f"{reach:g}-degree training range"
    )
