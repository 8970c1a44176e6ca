"""Record a finished PPN learning run in BENCHMARKS.md: the model against the mean-pose baseline
and against the method's figures (Tables 3.9 and 3.10), with rotation and error diagnostics.

    .venv/bin/python bench/learning_run.py --run RUN [--dataset dice|animal_toys] [--notes FILE]

Reads RUN/run.json, RUN/log.csv and RUN/eval/ (written by `python -m train ppn` or
`python -m train eval --run RUN --data DIR`); trains nothing.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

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


def main() -> None:
    from bench.report import update_section

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--dataset", choices=sorted(SOURCE), default="dice", help="which scene the run trained on")
    parser.add_argument("--scene", help="the scene the data was rendered from (default scenes/DATASET.yaml)")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    parser.add_argument("--notes", help="a markdown file whose text is added below the tables (the reading of them)")
    args = parser.parse_args()
    run = Path(args.run)
    meta = json.loads((run / "run.json").read_text())
    report = json.loads((run / "eval" / "report.json").read_text())
    baseline = json.loads((run / "eval" / "baseline.json").read_text())
    model, base = report["overall"]["class_mean"], baseline["overall"]["class_mean"]
    with (run / "log.csv").open(newline="") as f:
        log = list(csv.DictReader(f))
    train_rows = [r for r in log if r["kind"] == "train"]
    last = dict(train_rows[-1])
    from train.methods.ppn import OPTION_KEYS
    from train.run_folder import load_checkpoint

    last["step"] = load_checkpoint(run / "checkpoints" / "last.pt")["state"]["step"]
    s = meta["settings"]
    options = {k: v for k, v in meta.get("method_config", {}).items() if k in OPTION_KEYS}
    heading = f"## Learning run: tiny PPN on rendered {args.dataset.replace('_', ' ')} (bench/learning_run.py)"
    source = SOURCE[args.dataset]
    scene = args.scene or f"scenes/{args.dataset}.yaml"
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
    if confusion and confusion.get("parent_child"):
        lines += [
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
    lines += ["", "Pictures: RUN/learning_curve.png, RUN/predictions.png" + (
        ", RUN/eval/confusion.png." if confusion else "."), ""]  # fmt: skip
    if args.notes:
        lines += [Path(args.notes).read_text().strip(), ""]
    update_section(args.out, heading.split(" (bench/")[0], "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
