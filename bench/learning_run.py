"""Record a finished PPN learning run in BENCHMARKS.md: the model against the mean-pose baseline
and against the source's dice figures (Table 3.9), with error diagnostics.

    .venv/bin/python bench/learning_run.py --run RUN [--out BENCHMARKS.md]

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

SOURCE_DICE = {"add_s_10pct": 95.6, "add_auc": 87.2, "proj2d_5px": 99.3}  # Table 3.9, PPN + MARN, dice
ROWS = (
    ("add_s_10pct", "ADD(-S) < 10% of the diameter"),
    ("add_s_2cm", "ADD(-S) < 2 cm"),
    ("add_s_auc", "ADD(-S) AUC, 0-10 cm"),
    ("add_auc", "ADD AUC, 0-10 cm"),
    ("proj2d_5px", "2D-Proj < 5 px"),
)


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
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    parser.add_argument("--notes", help="a markdown file whose text is added below the tables (the reading of them)")
    args = parser.parse_args()
    run = Path(args.run)
    meta = json.loads((run / "run.json").read_text())
    model = json.loads((run / "eval" / "report.json").read_text())["overall"]["class_mean"]
    base = json.loads((run / "eval" / "baseline.json").read_text())["overall"]["class_mean"]
    with (run / "log.csv").open(newline="") as f:
        log = list(csv.DictReader(f))
    train_rows = [r for r in log if r["kind"] == "train"]
    last = dict(train_rows[-1])
    import torch

    last["step"] = torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)["state"]["step"]
    s = meta["settings"]
    lines = [
        "## Learning run: tiny PPN on rendered dice (bench/learning_run.py)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, no GPU; torch {meta['torch']}. Data: "
        f"`synthgen render scenes/dice.yaml` ({meta['train_samples']} train images; validation on the val split, "
        f"{model['n']} instances), Blender fast preset, built-in backgrounds. Command: `python -m train ppn "
        f"--data DATA --val DATA --out RUN --config {s['config']} --epochs {s['epochs']} "
        f"--max-minutes {s['max_minutes']} "
        f"--batch-size {s['batch_size']} --workers {s['num_workers']} --val-every {s['val_every']}`; "
        f"{last['step']} steps ({int(last['step']) * s['batch_size']} images, {int(last['epoch']) + 1} epochs) in "
        f"{float(last['elapsed_s']) / 60:.1f} min; final training loss {float(last['loss']):.3f}, "
        f"L_pose {float(last['pose_mm']):.1f} mm (first logged: {float(train_rows[0]['pose_mm']):.1f} mm).",
        "",
        "| metric (%) | tiny PPN | constant mean-pose baseline | source, dice (Table 3.9, full PPN + MARN) |",
        "| --- | ---: | ---: | ---: |",
    ]
    for key, label in ROWS:
        src = SOURCE_DICE.get(key)
        lines.append(f"| {label} | {model[key]:.1f} | {base[key]:.1f} | {'-' if src is None else f'{src:.1f}'} |")
    ev = run / "eval"
    lines += [
        "",
        "| diagnostics (medians over instances) | tiny PPN | baseline |",
        "| --- | ---: | ---: |",
        f"| instances detected | {_detected(ev / 'records.csv')} | 100% |",
        f"| ADD (mm) | {_median(ev / 'records.csv', 'add_m', 1000)} | "
        f"{_median(ev / 'baseline_records.csv', 'add_m', 1000)} |",
        f"| translation error (mm) | {_median(ev / 'records.csv', 't_err_m', 1000)} | "
        f"{_median(ev / 'baseline_records.csv', 't_err_m', 1000)} |",
        f"| depth error (mm) | {_median(ev / 'records.csv', 'z_err_m', 1000)} | "
        f"{_median(ev / 'baseline_records.csv', 'z_err_m', 1000)} |",
        f"| rotation error (deg) | {_median(ev / 'records.csv', 'rot_err_deg')} | "
        f"{_median(ev / 'baseline_records.csv', 'rot_err_deg')} |",
        f"| 2D-Proj error (px) | {_median(ev / 'records.csv', 'proj2d_px')} | "
        f"{_median(ev / 'baseline_records.csv', 'proj2d_px')} |",
        "",
        "Pictures: RUN/learning_curve.png, RUN/predictions.png.",
        "",
    ]
    if args.notes:
        lines += [Path(args.notes).read_text().strip(), ""]
    update_section(args.out, "## Learning run: tiny PPN on rendered dice", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
