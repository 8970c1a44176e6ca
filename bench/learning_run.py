"""Record a finished PPN learning run in BENCHMARKS.md: the model against the mean-pose baseline
and against the method's figures (Tables 3.9 and 3.10), with rotation and error diagnostics.

    .venv/bin/python -m bench.learning_run --run RUN [--dataset dice|animal_toys] [--notes FILE]

Reads RUN/run.json, RUN/log.csv and RUN/eval/ (written by `python -m train ppn` or
`python -m train eval --run RUN --data DIR`); trains nothing.

A run of the method's (grid) PPN gets one section per dataset. A run of the two-stage PPN
(`python -m train ppn --size cpu`, the CPU default; method_config "design": "two_stage") gets one
per dataset and time budget (the 15- and 60-minute runs apart), with issue 26's targets for that
budget (TARGETS), the two-stage diagnostics (RUN/eval/diagnostics.json: stage 2 on true crops
against stage 1's) and the first and last value of each logged loss term beside its chance level.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]

# The method's figures (Tables 3.9 and 3.10, full PPN + MARN, validation sets), in percent.
SOURCE = {
    "dice": {"add_s_10pct": 95.6, "add_s_auc": 87.2, "proj2d_5px": 99.3},
    "animal_toys": {"add_s_10pct": 89.36, "add_s_auc": 85.18, "proj2d_5px": 90.01, "class_acc": 81.2},
}
SOURCE_PER_CLASS = {  # Table 3.10: ADD(-S), ADD AUC, 2D-Proj
    "giraffe_parent": (97.5, 96.4, 98.3), "giraffe_child": (95.2, 93.8, 95.8),
    "zebra_parent": (97.3, 95.9, 98.7), "zebra_child": (95.2, 92.1, 95.5),
    "lion_parent": (92.7, 87.9, 93.4), "lion_child": (78.5, 69.2, 78.2),
    "elephant_parent": (93.5, 88.7, 94.1), "elephant_child": (81.0, 79.3, 81.6),
    "tiger_parent": (96.0, 95.2, 97.1), "tiger_child": (79.9, 72.6, 80.7),
    "rhino_parent": (89.4, 83.8, 89.9), "rhino_child": (76.1, 67.2, 76.8),
}  # fmt: skip
ROWS = (
    ("add_s_10pct", "ADD(-S) < 10% of the diameter"),
    ("add_s_2cm", "ADD(-S) < 2 cm"),
    ("add_s_auc", 'ADD(-S) AUC, 0-10 cm (the method\'s "ADD AUC")'),
    ("proj2d_5px", "2D-Proj < 5 px"),
    ("class_acc", "class accuracy"),
    ("rot_median_deg", "median rotation error (deg)"),
    ("rot_sym_median_deg", "median rotation error modulo symmetry (deg)"),
    ("rot_within_15", "rotation within 15 deg"),
    ("rot_within_30", "rotation within 30 deg"),
    ("rot_within_45", "rotation within 45 deg"),
    ("rot_sym_within_45", "rotation modulo symmetry within 45 deg"),
    ("face_acc", "die face toward the camera"),
)

# Issue 26's targets for the two-stage PPN, by (dataset, time budget in whole minutes): metric ->
# (comparison, value), the metric as train.evaluation.metrics reports it (percent; the rotation in degrees).
# A budget of DEMO_MINUTES or less is the demo's (its key carries DEMO_MINUTES).
DEMO_MINUTES = 3
TARGETS: dict[tuple[str, int], dict[str, tuple[str, float]]] = {
    ("animal_toys", 60): {"detected_pct": (">=", 90.0), "class_acc": (">=", 81.2), "rot_median_deg": ("<=", 30.0)},
    ("animal_toys", 15): {"detected_pct": (">=", 80.0), "class_acc": (">=", 60.0), "rot_median_deg": ("<=", 60.0)},
    ("dice", 60): {"rot_median_deg": ("<=", 45.0), "add_s_auc": (">", 69.2)},
    ("dice", DEMO_MINUTES): {"detected_pct": (">=", 80.0)},
}
TWO_STAGE_ROWS = (  # the Table 3.9 layout, class means
    ("add_s_10pct", "ADD(-S) < 10% of the diameter"),
    ("add_s_auc", 'ADD(-S) AUC, 0-10 cm (the method\'s "ADD AUC")'),
    ("proj2d_5px", "2D-Proj < 5 px"),
    ("class_acc", "class accuracy"),
    ("detected_pct", "detected (a detection of its class within half its apparent size)"),
    ("detected_any_class_pct", "detected by a detection of any class"),
    ("rot_median_deg", "median rotation error (deg)"),
)
# `python -m train ppn` flags of TrainSettings fields (the rest have no flag).
SETTING_FLAGS = (
    ("config", "--size"), ("epochs", "--epochs"), ("batch_size", "--batch-size"), ("lr", "--lr"),
    ("seed", "--seed"), ("num_workers", "--workers"), ("checkpoint_every", "--checkpoint-every"),
    ("val_every", "--val-every"), ("pose_loss", "--pose-loss"), ("weights", "--weights"),
)  # fmt: skip
_COMPARE = {">=": lambda a, b: a >= b, ">": lambda a, b: a > b, "<=": lambda a, b: a <= b, "<": lambda a, b: a < b}


def _f(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def _median(path: Path, key: str, scale: float = 1.0) -> str:
    if not path.exists():
        return "-"
    with path.open(newline="") as f:
        vals = [float(r[key]) * scale for r in csv.DictReader(f) if r.get(key) not in (None, "")]
    return f"{statistics.median(vals):.1f}" if vals else "-"


def _detected(path: Path) -> str:
    if not path.exists():
        return "-"
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return f"{100.0 * sum(r['add_m'] != '' for r in rows) / max(len(rows), 1):.1f}%"


def _confusion_lines(confusion: Mapping[str, Any] | None) -> list[str]:
    """The parent <-> child confusion block (empty without pairs)."""
    if not confusion or not confusion.get("parent_child"):
        return []
    lines = [
        "",
        "Parent <-> child confusion (share of the true class's instances predicted as the other of its pair):",
        "",
        "| pair | parent as child | child as parent | instances (parent, child) |",
        "| --- | ---: | ---: | ---: |",
    ]
    for pair in confusion["parent_child"]:
        lines.append(
            f"| {pair['parent']} / {pair['child']} | {_f(pair['parent_as_child'])}% | "
            f"{_f(pair['child_as_parent'])}% | {pair['n_parent']}, {pair['n_child']} |"
        )
    return lines


def _read_log(run: Path) -> list[dict[str, str]]:
    with (run / "log.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def grid_section(run: Path, dataset: str, scene: str | None = None) -> tuple[str, list[str]]:
    """The section of a grid-PPN run: (the key update_section finds it by, its lines)."""
    meta = json.loads((run / "run.json").read_text())
    report = json.loads((run / "eval" / "report.json").read_text())
    baseline = json.loads((run / "eval" / "baseline.json").read_text())
    model, base = report["overall"]["class_mean"], baseline["overall"]["class_mean"]
    log = _read_log(run)
    train_rows = [r for r in log if r["kind"] == "train"]
    last = dict(train_rows[-1])
    from train.ppn.method import OPTION_KEYS
    from train.run.run_folder import load_checkpoint

    last["step"] = load_checkpoint(run / "checkpoints" / "last.pt")["state"]["step"]
    s = meta["settings"]
    options = {k: v for k, v in meta.get("method_config", {}).items() if k in OPTION_KEYS}
    heading = f"## Learning run: tiny PPN on rendered {dataset.replace('_', ' ')} (bench/learning_run.py)"
    source = SOURCE[dataset]
    scene = scene or f"scenes/{dataset}.yaml"
    lines = [
        heading,
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, no GPU; torch {meta['torch']}. Data: "
        f"`synthgen render {scene}` ({meta['train_samples']} train images; validation on the "
        f"val split, {model['n']} instances), Blender fast preset, exposure on, built-in backgrounds. Command: "
        f"`python -m train ppn --data DATA --val DATA --out RUN --config {s['config']} --epochs {s['epochs']} "
        f"--max-minutes {s['max_minutes']} --batch-size {s['batch_size']} --lr {s['lr']} "
        f"--workers {s['num_workers']} --val-every {s['val_every']}`, method options {options}; "
        f"{last['step']} steps ({int(last['step']) * s['batch_size']} images, {int(last['epoch']) + 1} epochs) in "
        f"{float(last['elapsed_s']) / 60:.1f} min; final training loss {float(last['loss']):.3f}, "
        f"L_pose {float(last['pose_mm']):.1f} mm (first logged: {float(train_rows[0]['pose_mm']):.1f} mm).",
        "",
        "| metric (%, class mean) | tiny PPN | constant mean-pose baseline | the method (Table 3.9, full PPN + MARN) |",
        "| --- | ---: | ---: | ---: |",
    ]
    for key, label in ROWS:
        if model.get(key) is None and base.get(key) is None:
            continue
        lines.append(f"| {label} | {_f(model.get(key))} | {_f(base.get(key))} | {_f(source.get(key))} |")
    ev = run / "eval"
    lines += [
        "",
        "| diagnostics (medians over instances) | tiny PPN | baseline |",
        "| --- | ---: | ---: |",
        f"| instances detected | {_detected(ev / 'records.csv')} | 100% |",
    ]
    for key, label, scale in (
        ("add_m", "ADD (mm)", 1000), ("t_err_m", "translation error (mm)", 1000),
        ("z_err_m", "depth error (mm)", 1000), ("proj2d_px", "2D-Proj error (px)", 1),
    ):  # fmt: skip
        ours, theirs = _median(ev / "records.csv", key, scale), _median(ev / "baseline_records.csv", key, scale)
        lines.append(f"| {label} | {ours} | {theirs} |")
    if len(report["per_class"]) > 1:
        lines += [
            "",
            "Per class (Table 3.10 layout; ours / the method's), with the rotation figures:",
            "",
            "| class | ADD(-S) | ADD AUC | 2D-Proj | class acc | median rot (deg) | rot <= 30 | "
            "the method: ADD(-S) / ADD AUC / 2D-Proj |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for row in [*report["per_class"], model]:
            src = SOURCE_PER_CLASS.get(row["class_name"])
            src_cell = " / ".join(f"{v:.1f}" for v in src) if src else (
                " / ".join(f"{source[k]:.2f}" for k in ("add_s_10pct", "add_s_auc", "proj2d_5px"))
                if row is model else "-"
            )  # fmt: skip
            lines.append(
                f"| {row['class_name']} | {_f(row['add_s_10pct'])} | {_f(row['add_s_auc'])} | "
                f"{_f(row['proj2d_5px'])} | {_f(row.get('class_acc'))} | {_f(row.get('rot_median_deg'))} | "
                f"{_f(row.get('rot_within_30'))} | {src_cell} |"
            )
    confusion = report.get("confusion")
    lines += _confusion_lines(confusion)
    lines += ["", "Pictures: RUN/learning_curve.png, RUN/predictions.png" + (
        ", RUN/eval/confusion.png." if confusion else "."), ""]  # fmt: skip
    return heading.split(" (bench/")[0], lines


def is_two_stage(meta: Mapping[str, Any]) -> bool:
    """Whether a run.json is the two-stage PPN's (train.ppn.two_stage)."""
    return meta.get("method_config", {}).get("design") == "two_stage"


def budget_minutes(settings: Mapping[str, Any]) -> int | None:
    """The run's time budget, whole minutes (settings max_minutes rounded; None without one)."""
    minutes = settings.get("max_minutes")
    return None if minutes is None else round(float(minutes))


def targets_for(dataset: str, budget: int | None) -> dict[str, tuple[str, float]]:
    """Issue 26's targets of a dataset and budget (TARGETS; {} where it sets none)."""
    if budget is None:
        return {}
    return dict(TARGETS.get((dataset, DEMO_MINUTES if budget <= DEMO_MINUTES else budget), {}))


def target_cell(value: float | None, target: tuple[str, float] | None) -> str:
    """ "met (>= 90.0)", "missed (>= 90.0)", "not measured (>= 90.0)"; "" without a target."""
    if target is None:
        return ""
    op, bound = target
    what = f"({op} {bound:g})"
    if value is None:
        return f"not measured {what}"
    return f"{'met' if _COMPARE[op](float(value), bound) else 'missed'} {what}"


def chance_levels(method_config: Mapping[str, Any], num_classes: int) -> dict[str, float]:
    """The logged terms' values of a network that knows nothing: "class" ln C (cross-entropy over C
    classes), "rot" ln(anchors) (cross-entropy over the rotation anchors: method_config "anchors",
    or 4096 for one class and 1024 for several when 0, train.ppn.two_stage_network.TwoStageConfig) and
    "recall_p99" 0.01 (the share of the true centre cells among the top 1% of cells when the
    scores say nothing)."""
    from train.ppn.two_stage_network import TwoStageConfig

    anchors = TwoStageConfig(num_classes=num_classes, anchors=int(method_config.get("anchors") or 0)).anchor_count
    return {"class": math.log(num_classes), "rot": math.log(anchors), "recall_p99": 0.01}


def _chance_text(key: str, value: float, num_classes: int) -> str:
    if key == "class":
        return f"{value:.3f} (ln {num_classes})"
    if key == "rot":
        return f"{value:.3f} (ln {round(math.exp(value))})"
    return f"{value:.3f}"


def command_line(meta: Mapping[str, Any]) -> str:
    """The `python -m train ppn` command of a run: its data, budget and the settings it set
    otherwise than the CPU defaults (size "cpu" and its schedule, train.__main__)."""
    from train.__main__ import size_schedule
    from train.run.run_folder import TrainSettings

    s = meta["settings"]
    defaults = {**vars(TrainSettings()), "config": "cpu"}
    defaults.update(size_schedule(str(s.get("config", "cpu"))))
    parts = ["python -m train ppn", "--online SCENE.yaml" if meta.get("online") else "--data DATA"]
    if meta.get("val"):
        parts.append("--val VAL")
    parts.append("--out RUN")
    if s.get("max_minutes") is not None:
        parts.append(f"--max-minutes {float(s['max_minutes']):g}")
    for key, flag in SETTING_FLAGS:
        if key in s and s[key] != defaults.get(key):
            value = s[key]
            parts.append(f"{flag} {value:g}" if isinstance(value, float) else f"{flag} {value}")
    if s.get("augment") is False:
        parts.append("--no-augment")
    flagged = {k for k, _ in SETTING_FLAGS} | {"augment", "max_minutes"}
    other = {k: v for k, v in s.items() if k not in flagged and k in defaults and v != defaults[k]}
    text = f"`{' '.join(parts)}`"
    return text + (f" (settings without a flag, not the defaults: {other})" if other else "")


def _last_step(run: Path, log: Sequence[Mapping[str, str]]) -> int:
    """The run's steps: its last checkpoint's, else the last log row's."""
    checkpoint = run / "checkpoints" / "last.pt"
    if checkpoint.exists():
        from train.run.run_folder import load_checkpoint

        return int(load_checkpoint(checkpoint)["state"]["step"])
    return max(int(r["step"]) for r in log)


def _timing_text(meta: Mapping[str, Any]) -> str:
    t = meta.get("step_timing")
    if not t:
        return ""
    return (
        f"; {t['seconds_per_step_median']:.2f} s a step (median; mean {t['seconds_per_step_mean']:.2f}, "
        f"over {t['steps']} steps), {100 * t['data_wait_share']:.1f}% of it waiting for data"
    )


def _curve_lines(
    log: Sequence[Mapping[str, str]], fields: Sequence[str], method_config: Mapping[str, Any], num_classes: int
) -> list[str]:
    """The training curve: each logged field's first and last value and its chance level."""
    train_rows = [r for r in log if r["kind"] == "train"]
    chance = chance_levels(method_config, num_classes)
    lines = [
        "",
        "Training curve (RUN/log.csv; the chance level: a network that knows nothing):",
        "",
        "| logged | first (step) | last (step) | chance |",
        "| --- | ---: | ---: | ---: |",
    ]
    for key in fields:
        rows = [r for r in train_rows if r.get(key) not in (None, "")]
        if not rows:
            continue
        first, last = rows[0], rows[-1]
        level = _chance_text(key, chance[key], num_classes) if key in chance else "-"
        lines.append(
            f"| {key} | {float(first[key]):.3f} ({first['step']}) | {float(last[key]):.3f} ({last['step']}) | {level} |"
        )
    return lines


def _diagnostic_lines(diagnostics: Mapping[str, Any] | None) -> list[str]:
    """The two-stage diagnostics, pooled: stage 2 on true crops against stage 1's crops, and depth."""
    if diagnostics is None:
        return ["", "No RUN/eval/diagnostics.json: `python -m train eval --run RUN --data DATA` writes it."]
    p = diagnostics["pooled"]
    lines = [
        "",
        f"Which stage the errors come from (RUN/eval/diagnostics.json, {diagnostics['n']} instances at least "
        f"{100 * diagnostics['min_crop_visib']:.0f}% visible, pooled): stage 2 on a crop at the true centre "
        "and size against stage 2 on stage 1's crop.",
        "",
        "| diagnostic | gt crops | stage-1 crops |",
        "| --- | ---: | ---: |",
    ]

    def rot(crop: str, group: str, key: str) -> str:
        r = p.get(crop, {}).get(group)
        return _f(None if r is None else r.get(key))

    for group, key, label in (
        ("rotation", "median_deg", "median rotation error (deg)"),
        ("rotation", "within_30_pct", "rotation within 30 deg (%)"),
        ("rotation", "within_45_pct", "rotation within 45 deg (%)"),
        ("rotation_sym", "median_deg", "median rotation error modulo symmetry (deg)"),
    ):
        lines.append(f"| {label} | {rot('gt_crop', group, key)} | {rot('stage1_crop', group, key)} |")
    lines.append(
        f"| class accuracy (%) | {_f(p.get('gt_crop', {}).get('class_accuracy_pct'))} | "
        f"{_f(p.get('stage1_crop', {}).get('class_accuracy_pct'))} |"
    )
    depth = p.get("depth", {})

    def dz(key: str, field: str) -> str:
        d = depth.get(key)
        return _f(None if d is None else d.get(field))

    lines += [
        "",
        "| depth on the stage-1 crop | stage 1 (t_z = f d / s) | after stage 2's residual |",
        "| --- | ---: | ---: |",
        f"| median abs error (mm) | {dz('stage1', 'median_abs_mm')} | {dz('residual', 'median_abs_mm')} |",
        f"| median relative error (%) | {dz('stage1', 'median_rel_pct')} | {dz('residual', 'median_rel_pct')} |",
    ]
    return lines


def two_stage_section(run: Path, dataset: str, scene: str | None = None) -> tuple[str, list[str]]:
    """The section of a two-stage PPN run (module docstring): (the key update_section finds it by, its lines)."""
    from bench.report import machine_description
    from train.ppn.two_stage import TwoStageMethod

    meta = json.loads((run / "run.json").read_text())
    ev = run / "eval"
    report = json.loads((ev / "report.json").read_text())
    baseline = json.loads((ev / "baseline.json").read_text())
    diag_path = ev / "diagnostics.json"
    diagnostics = json.loads(diag_path.read_text()) if diag_path.exists() else None
    model, base = report["overall"]["class_mean"], baseline["overall"]["class_mean"]
    log = _read_log(run)
    train_rows = [r for r in log if r["kind"] == "train"]
    s, config = meta["settings"], meta.get("method_config", {})
    num_classes = len(meta.get("class_names") or []) or int(config.get("num_classes", 1))
    budget = budget_minutes(s)
    budget_text = f"{budget} min" if budget is not None else f"{s['epochs']} epochs, no time budget"
    heading = f"## Learning run: two-stage PPN (--size {s['config']}), {dataset}, {budget_text} (bench/learning_run.py)"
    source, targets = SOURCE[dataset], targets_for(dataset, budget)
    steps = _last_step(run, log)
    images = steps * int(s["batch_size"]) * int(meta.get("world_size") or 1)
    last = train_rows[-1]
    lines = [
        heading,
        "",
        f"Machine: {machine_description()}; torch {meta['torch']}, {meta.get('threads', '?')} threads. Data: "
        f"`synthgen render {scene or f'scenes/{dataset}.yaml'}` ({meta['train_samples']} train images; "
        f"validation on the val split, {model['n']} instances). Command: {command_line(meta)}; "
        f"{steps} steps ({images} images, {int(last['epoch']) + 1} epochs) in "
        f"{float(last['elapsed_s']) / 60:.1f} min{_timing_text(meta)}.",
        "",
        "| metric (%, class mean) | two-stage PPN | constant mean-pose baseline | "
        "the method (Table 3.9, full PPN + MARN) |" + (" issue 26 target |" if targets else ""),
        "| --- | ---: | ---: | ---: |" + (" --- |" if targets else ""),
    ]
    for key, label in TWO_STAGE_ROWS:
        row = f"| {label} | {_f(model.get(key))} | {_f(base.get(key))} | {_f(source.get(key))} |"
        lines.append(row + (f" {target_cell(model.get(key), targets.get(key))} |" if targets else ""))
    if targets:
        met = sum(target_cell(model.get(k), t).startswith("met") for k, t in targets.items())
        lines += ["", f"Issue 26 targets for {dataset} at {budget_text}: {met} of {len(targets)} met."]
    if len(report["per_class"]) > 1:
        lines += [
            "",
            "Per class (Table 3.10 layout; ours / the method's):",
            "",
            "| class | ADD(-S) | ADD AUC | 2D-Proj | class acc | detected | detected any class | median rot (deg) | "
            "the method: ADD(-S) / ADD AUC / 2D-Proj |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for row in [*report["per_class"], model]:
            src = SOURCE_PER_CLASS.get(row["class_name"])
            if src:
                src_cell = " / ".join(f"{v:.1f}" for v in src)
            elif row is model and "add_s_10pct" in source:
                src_cell = " / ".join(f"{source[k]:.2f}" for k in ("add_s_10pct", "add_s_auc", "proj2d_5px"))
            else:
                src_cell = "-"
            lines.append(
                f"| {row['class_name']} | {_f(row.get('add_s_10pct'))} | {_f(row.get('add_s_auc'))} | "
                f"{_f(row.get('proj2d_5px'))} | {_f(row.get('class_acc'))} | {_f(row.get('detected_pct'))} | "
                f"{_f(row.get('detected_any_class_pct'))} | {_f(row.get('rot_median_deg'))} | {src_cell} |"
            )
    lines += _diagnostic_lines(diagnostics)
    lines += _curve_lines(log, ("loss", *TwoStageMethod.log_fields), config, num_classes)
    confusion = report.get("confusion")
    lines += _confusion_lines(confusion)
    pictures = ["RUN/learning_curve.png", "RUN/predictions.png"]
    pictures += ["RUN/eval/depth.png"] if diagnostics is not None else []
    pictures += ["RUN/eval/confusion.png"] if confusion else []
    lines += ["", f"Pictures: {', '.join(pictures)}.", ""]
    return heading, lines


def main(argv: Sequence[str] | None = None) -> None:
    from bench.report import update_section

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--dataset", choices=sorted(SOURCE), default="dice", help="which scene the run trained on")
    parser.add_argument("--scene", help="the scene the data was rendered from (default scenes/DATASET.yaml)")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    parser.add_argument("--notes", help="a markdown file whose text is added below the tables (the reading of them)")
    args = parser.parse_args(argv)
    run = Path(args.run)
    meta = json.loads((run / "run.json").read_text())
    build = two_stage_section if is_two_stage(meta) else grid_section
    key, lines = build(run, args.dataset, args.scene)
    if args.notes:
        lines += [Path(args.notes).read_text().strip(), ""]
    update_section(args.out, key, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
