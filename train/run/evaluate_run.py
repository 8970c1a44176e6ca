"""Scoring a training run's folder: `python -m train eval --run RUN --data DIR` (and what `ppn` runs after training).

`evaluate_run` loads the run (train.run.run_folder.load_run), scores its model and the mean-pose baseline with
train.evaluation.evaluate.evaluate_model, and writes the tables, the per-instance records, the confusion matrix
and the method's own diagnostics into RUN/eval.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from synthgen.core.files import write_text_atomic
from train.data.batch import Batch
from train.data.streams import make_loader
from train.evaluation.evaluate import evaluate_model, write_bop_results, write_records
from train.method import Method
from train.run.jobs import EvalJob
from train.run.run_folder import RunError, load_run, resolve_split

__all__ = ["evaluate_run", "require_detector", "write_diagnostics"]


def require_detector(method: Method, run_dir: str | Path) -> None:
    """RunError naming the run and the command to use when its method detects nothing (a MARN run)."""
    if not method.detects:
        raise RunError(
            f"{run_dir}: a {method.name} run refines given poses and detects nothing; score it with "
            f"`python -m train eval --run {run_dir} --data DIR --refine K`, or refine a PPN run's detections "
            f"with `python -m train eval --run PPN_RUN --marn {run_dir} --data DIR --refine K`"
        )


def evaluate_run(
    run_dir: str | Path, job: EvalJob, *, progress: bool = True, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Evaluate a run's model (and the mean-pose baseline) on a dataset; print and write the tables.

    Args:
        run_dir: a folder written by `python -m train ppn` (train.run.loop.train_run).
        job: the dataset, split, device, checkpoint ("best" falls back to "last"), models folder and
            image cap (train.run.jobs.EvalJob). job.out_dir (default RUN/eval) gets report.{json,csv},
            baseline.{json,csv}, the per-instance records (records.csv, baseline_records.csv), the
            method's tables (method_tables.txt) and, with several classes, the confusion matrix
            (confusion.png); for a method with `diagnostics` (a callable (loader, max_images) -> dict,
            read in a second pass over the same images; the two-stage PPN's
            train.ppn.two_stage_diagnostics), also diagnostics.json and depth.png (`write_diagnostics`).
            job.json_path: also the model's report JSON (and CSV beside it). job.bop_results: also every
            detection as a BOP challenge results CSV (`write_bop_results`; module docstring for scene_id,
            im_id, units and time).
        progress: show a progress bar. log: where the tables and lines go.

    Returns:
        {"report": model report, "baseline": baseline report} (train.evaluation.metrics.build_report dicts), and
        "diagnostics" (the method's dict) when the method has them.

    Raises:
        train.run.run_folder.RunError: no run, checkpoint or models folder, naming what is missing.
    """
    from train.evaluation.metrics import build_report, format_report, write_report

    run = load_run(run_dir, job.device, job.checkpoint, models=job.models, data=job.data)
    method = run.method
    require_detector(method, run_dir)
    split = job.split if job.split is not None else resolve_split(job.data, "val")

    def loader() -> Iterable[Batch]:
        kwargs = run.settings.loader_kwargs(False, int(run.meta["max_objects"]))
        return make_loader(job.data, split=split, input_size=method.input_size, **{**kwargs, "on_error": job.on_error})

    bop_rows: list[dict[str, Any]] | None = [] if job.bop_results is not None else None
    records, base_records = evaluate_model(
        method, loader(), run.objects, run.stats, job.max_images, progress, bop_results=bop_rows
    )
    report, baseline = build_report(records), build_report(base_records)
    out = Path(job.out_dir) if job.out_dir is not None else Path(run_dir) / "eval"
    out.mkdir(parents=True, exist_ok=True)
    write_report(report, out / "report.json", out / "report.csv")
    write_report(baseline, out / "baseline.json", out / "baseline.csv")
    write_records(records, out / "records.csv")
    write_records(base_records, out / "baseline_records.csv")
    diagnose = getattr(method, "diagnostics", None)  # a method's own diagnostics (the two-stage PPN's)
    diagnostics = diagnose(loader(), job.max_images) if callable(diagnose) else None
    diagnostic_lines = [] if diagnostics is None else write_diagnostics(diagnostics, out)
    if job.json_path is not None:
        write_report(report, job.json_path, Path(job.json_path).with_suffix(".csv"))
    tables = _write_tables(method, (report, baseline), job, out, bop_rows, log)
    log(f"{method.label} on {job.data}{f' [{split}]' if split else ''}, {len(records)} instances:")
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


def _dataset_name(data: str) -> str:
    """How tables name a dataset: its folder's name (or the URLs as given)."""
    return Path(str(data).rstrip("/")).name or str(data)


def _write_tables(
    method: Method,
    reports: tuple[dict[str, Any], dict[str, Any]],
    job: EvalJob,
    out: Path,
    bop_rows: list[dict[str, Any]] | None,
    log: Callable[[str], None],
) -> str:
    """OUT/method_tables.txt (the model's and the baseline's), OUT/confusion.png and the BOP results CSV;
    returns the model's tables."""
    from train.evaluation.metrics import format_method_tables
    from train.evaluation.plot import plot_confusion

    report, baseline = reports
    dataset = _dataset_name(job.data)
    tables = format_method_tables(report, dataset)
    base_tables = format_method_tables(baseline, f"{dataset}, mean-pose baseline")
    write_text_atomic(out / "method_tables.txt", f"{method.label}\n\n{tables}\n\nBaseline\n\n{base_tables}\n")
    if report["confusion"] is not None:
        plot_confusion(report["confusion"], out / "confusion.png", f"{method.label} on {dataset}")
        log(f"confusion matrix -> {out / 'confusion.png'}")
    if job.bop_results is not None:
        write_bop_results(bop_rows or [], job.bop_results)
        log(f"BOP results: {len(bop_rows or [])} detections -> {job.bop_results}")
    return tables


def write_diagnostics(diagnostics: dict[str, Any], out: Path) -> list[str]:
    """A method's diagnostics (Method.diagnostics) -> OUT/diagnostics.json and, for the two-stage PPN's crop
    diagnostics (they have "depth_pairs_mm"), OUT/depth.png; returns the lines to print."""
    write_text_atomic(out / "diagnostics.json", json.dumps(diagnostics, indent=1, allow_nan=False) + "\n")
    lines = [f"diagnostics -> {out / 'diagnostics.json'}"]
    if "depth_pairs_mm" in diagnostics:
        from train.ppn.two_stage_diagnostics import plot_depth, summary_lines

        plot_depth(diagnostics["depth_pairs_mm"], out / "depth.png")
        lines = summary_lines(diagnostics) + [f"diagnostics -> {out / 'diagnostics.json'}, {out / 'depth.png'}"]
    return lines
