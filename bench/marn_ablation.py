"""MARN's ablation study (the method's Tables 3.3 and 3.6): the four variants trained on the same data
and budget, then each refining the same perturbed val poses 0, 1 and 2 times; the table written to
BENCHMARKS.md.

    .venv/bin/python -m bench.marn_ablation --data DATA --root RUNS [--max-minutes M | --epochs E]
        [--parallel 2] [--threads 1] [--only v1,v4] [--config tiny] [--notes FILE] [-- MARN FLAGS]

    v1  visual features only            v3  + one attention map
    v2  + flow, fused by concatenation   v4  + N attention maps (the method's MARN)

DATA is a dataset folder with train and val splits (e.g. `synthgen render bench/scenes/dice_320x240.yaml`).
Every variant is `python -m train marn --variant V` with the same seed, batch, budget and extra
flags (after `--`); its final evaluation (train.run.refine_eval, 2 iterations on the val split's
perturbed ground truth, the same draws for every variant) gives the rows. A variant whose
RUNS/V/eval/refine_report.json exists is not trained again.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from bench.variants import checkpoint_steps, train_once

REPO = Path(__file__).resolve().parents[1]

VARIANTS = {
    "v1": "visual features only",
    "v2": "+ flow, fused by concatenation",
    "v3": "+ one attention map",
    "v4": "+ N attention maps (MARN)",
}
FIGURES = (("add_s_10pct", "ADD(-S) < 10% d"), ("add_s_auc", "ADD(-S) AUC"), ("proj2d_5px", "2D-Proj < 5 px"))


def run_variant(name: str, args: argparse.Namespace) -> dict:
    out = Path(args.root) / name
    report = out / "eval" / "refine_report.json"
    cmd = [
        "marn", "--data", args.data, "--val", args.data, "--out", str(out), "--config", args.config,
        "--variant", name, "--epochs", str(args.epochs), "--batch-size", str(args.batch_size),
        *(["--max-minutes", str(args.max_minutes)] if args.max_minutes else []),
        "--workers", "1", "--seed", "0", "--no-progress", *args.marn_flags,
    ]  # fmt: skip
    wall = train_once(cmd, out, args.threads, report)
    result = json.loads(report.read_text())
    return {"name": name, "result": result, "wall_s": wall, "steps": checkpoint_steps(out)}


def main() -> None:
    from bench.report import update_section

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--root", required=True, help="folder of the runs, one subfolder per variant")
    parser.add_argument("--config", default="tiny", choices=("tiny", "full"))
    parser.add_argument("--epochs", type=int, default=200)
    parser.add_argument("--max-minutes", type=float, help="a wall-clock budget per variant")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--parallel", type=int, default=1, help="variants trained at once")
    parser.add_argument("--threads", type=int, default=max(1, (os.cpu_count() or 1) // 2))
    parser.add_argument("--only", help="comma-separated variants (default: all four)")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    parser.add_argument("--notes", help="a markdown file whose text is added below the table")
    parser.add_argument("marn_flags", nargs="*", help="after --: further `python -m train marn` flags")
    args = parser.parse_args()
    names = args.only.split(",") if args.only else list(VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    with ThreadPoolExecutor(args.parallel) as pool:
        results = list(pool.map(lambda n: run_variant(n, args), names))

    budget = f"--max-minutes {args.max_minutes:g}" if args.max_minutes else f"--epochs {args.epochs}"
    extra = " -- " + " ".join(args.marn_flags) if args.marn_flags else ""
    head = "| variant | what it has | iteration | " + " | ".join(label for _, label in FIGURES)
    lines = [
        "## MARN ablation: the four variants on the same data and budget (bench/marn_ablation.py)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, no GPU; {args.parallel} run(s) at a time, "
        f"{args.threads} torch thread(s) each. Data: {Path(args.data).name}; training on its train split's "
        "ground truth perturbed by 5-45 degrees and 0-1 diameter (the method's ranges), scored on the val "
        "split's perturbed ground truth (the same draws for every variant; iteration 0 is the perturbed input). "
        f"Command: `python -m bench.marn_ablation --data DATA --root RUNS {budget} --parallel {args.parallel} "
        f"--threads {args.threads} --config {args.config}{extra}`; batch {args.batch_size}, seed 0.",
        "",
        head + " | median ADD (mm) | steps | wall min |",
        "|" + " --- |" * (len(FIGURES) + 6),
    ]
    for r in results:
        reports, medians = r["result"]["iterations"], r["result"]["median_add_mm"]
        for k, report in enumerate(reports):
            row = report["overall"]["class_mean"]
            cells = ["-" if row.get(key) is None else f"{row[key]:.1f}" for key, _ in FIGURES]
            tail = (
                f" | {medians[k]:.1f} | {r['steps']} | {r['wall_s'] / 60:.1f} |"
                if k == 0
                else f" | {medians[k]:.1f} | | |"
            )
            lines.append(f"| {r['name']} | {VARIANTS[r['name']]} | {k} | " + " | ".join(cells) + tail)
    lines.append("")
    if args.notes:
        lines += [Path(args.notes).read_text().strip(), ""]
    update_section(args.out, lines[0], "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
