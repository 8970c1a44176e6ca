"""Rotation experiments: the tiny PPN trained once per candidate change, on the same data and the
same number of steps, one change at a time against the unchanged baseline; the rotation figures
of each run written to BENCHMARKS.md.

    .venv/bin/python -m bench.rotation_experiments --data DATA --root RUNS [--epochs 3]
        [--max-minutes M] [--parallel 2] [--threads 1] [--only base,rot6d,...] [--notes FILE]

DATA is a dataset folder rendered by `synthgen render scenes/dice.yaml` (its train split trains,
its val split evaluates). The budget is a number of steps (--epochs passes over the train split),
so runs that share the machine (--parallel) still get the same budget; or, with --max-minutes,
the same wall-clock time for runs started together (--parallel = the number of variants), each
fitting its schedule to it. The wall time and steps of each are reported beside it. A variant
whose RUNS/NAME/eval/report.json exists is not trained again, so an interrupted sweep resumes.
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

# name -> (what changed, extra `python -m train ppn` flags); each differs from "base" in one thing.
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "base": ("baseline: quaternion, disentangled L_pose 1:1, 320 input, lr 1e-3", []),
    "rot6d": ("6D rotation output (Gram-Schmidt)", ["--rotation", "6d"]),
    "rotloss": ("sign-invariant quaternion loss, weight 1", ["--rot-loss-weight", "1"]),
    "rot6d_loss": ("6D output + direct rotation loss, weight 1", ["--rotation", "6d", "--rot-loss-weight", "1"]),
    "posew3": ("L_pose rotation part weighted 3:1", ["--pose-weights", "3,1"]),
    "symearly": ("symmetric L_pose for every class in the first 50% of steps", ["--sym-early", "0.5"]),
    "in416": ("input 416x416 (tiny widths)", ["--input-size", "416"]),
    "lr3e-3": ("learning rate 3e-3", ["--lr", "3e-3"]),
    "crop": ("crop rotation head (anchor classification on object crops)", ["--rotation-head", "crop"]),
}

FIGURES = (
    ("rot_median_deg", "median rot (deg)"),
    ("rot_sym_median_deg", "median rot mod 24 (deg)"),
    ("rot_within_15", "<=15"),
    ("rot_within_30", "<=30"),
    ("rot_within_45", "<=45"),
    ("rot_sym_within_15", "mod 24 <=15"),
    ("face_acc", "face toward camera %"),
    ("add_s_auc", "ADD(-S) AUC"),
)


def run_variant(name: str, args: argparse.Namespace) -> dict:
    """Train and evaluate one variant (or read its finished report); its figures and wall time."""
    out = Path(args.root) / name
    report = out / "eval" / "report.json"
    cmd = [
        "ppn", "--data", args.data, "--val", args.data, "--out", str(out),
        "--config", "tiny", "--epochs", str(args.epochs), "--batch-size", str(args.batch_size),
        *(["--max-minutes", str(args.max_minutes)] if args.max_minutes else []),
        "--workers", "1", "--val-every", "0", "--seed", "0", "--no-progress", *VARIANTS[name][1],
    ]  # fmt: skip
    wall = train_once(cmd, out, args.threads, report)
    rep = json.loads(report.read_text())["overall"]["class_mean"]
    base = json.loads((out / "eval" / "baseline.json").read_text())["overall"]["class_mean"]
    steps = checkpoint_steps(out)
    return {"name": name, "report": rep, "baseline": base, "wall_s": wall, "steps": steps}


def _cell(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def main() -> None:
    from bench.report import update_section

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--scene", default="scenes/dice.yaml", help="the scene DATA was rendered from (for the record)")
    parser.add_argument("--root", required=True, help="folder of the runs, one subfolder per variant")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--max-minutes", type=float, help="a wall-clock budget per run instead of --epochs alone")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--parallel", type=int, default=1, help="variants trained at once")
    parser.add_argument("--threads", type=int, default=max(1, (os.cpu_count() or 1) // 2))
    parser.add_argument("--only", help="comma-separated variant names (default: all)")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    parser.add_argument("--notes", help="a markdown file whose text is added below the table")
    args = parser.parse_args()
    names = args.only.split(",") if args.only else list(VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    with ThreadPoolExecutor(args.parallel) as pool:
        results = list(pool.map(lambda n: run_variant(n, args), names))

    base = results[0]["baseline"]
    budget_flag = f" --max-minutes {args.max_minutes:g}" if args.max_minutes else ""
    budget = (f"{args.max_minutes:g} minutes of training (at most {args.epochs} epochs), all started together"
              if args.max_minutes else f"{args.epochs} epochs")  # fmt: skip
    head = "| variant | what changed | " + " | ".join(label for _, label in FIGURES) + " | steps | wall min |"
    lines = [
        "## Rotation experiments: tiny PPN on dice (bench/rotation_experiments.py)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, no GPU; {args.parallel} runs at a time, "
        f"{args.threads} torch thread(s) each. Data: `{args.scene}` rendered ({Path(args.data).name}, "
        f"exposure on), validation split. Command: `python -m bench.rotation_experiments --data DATA --root RUNS "
        f"--epochs {args.epochs}{budget_flag} --parallel {args.parallel} --threads {args.threads}`. Every variant: "
        f"{budget}, batch {args.batch_size}, seed 0; each changes one thing against `base`. "
        "Rotation figures over the detected instances; 'mod 24' is the error modulo the die's computed "
        "symmetry group (the bare cube's 24 rotations); percentages are shares of instances.",
        "",
        head,
        "|" + " --- |" * (len(FIGURES) + 4),
    ]
    for r in results:
        cells = [_cell(r["report"].get(key)) for key, _ in FIGURES]
        tail = f" | {r['steps']} | {r['wall_s'] / 60:.1f} |"
        lines.append(f"| {r['name']} | {VARIANTS[r['name']][0]} | " + " | ".join(cells) + tail)
    cells = [_cell(base.get(key)) for key, _ in FIGURES]
    lines.append("| mean pose | constant mean-pose baseline | " + " | ".join(cells) + " | - | - |")
    lines.append("")
    if args.notes:
        lines += [Path(args.notes).read_text().strip(), ""]
    update_section(args.out, lines[0], "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
