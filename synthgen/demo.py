"""The main job on embedded defaults: what `make demo` runs.

Today: build and check the built-in assets, draw their turntable sheets, sample
Eq. 3.12 poses for the dice and animal-toy scenes and draw them, and render a few dice
samples with each backend (masks drawn beside each image), render a small dice
dataset into shards, check it, and draw its preview and statistics, then train the tiny
PPN on it for a few minutes and print its evaluation tables (and the mean-pose baseline's).
"""

from __future__ import annotations

import time
from pathlib import Path

__all__ = ["run_demo"]

REPO = Path(__file__).resolve().parents[1]


def run_demo(out: Path, train_minutes: float = 3.0) -> None:
    """Run every stage that exists on the built-in assets and scenes, writing into `out`."""
    from synthgen.assets.build import build_builtin_assets
    from synthgen.cli import main as cli
    from synthgen.render.factory import run_in_fresh_process

    out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    print("== building and checking the built-in assets")
    for line in build_builtin_assets():
        print("  " + line)
    print("== class table")
    cli(["assets", "list"])
    print("== turntable sheets")
    cli(["assets", "show", "die", "--out", str(out / "die_sheet.png")])
    cli(["assets", "show", "toys", "--out", str(out / "toys_sheet.png"), "--views", "5"])
    print("== Eq. 3.12 in-view poses")
    for scene in ("dice", "animal_toys"):
        cli(["poses", str(REPO / "scenes" / f"{scene}.yaml"), "--out", str(out / f"poses_{scene}.png"), "--n", "8"])
    print("== a small dice dataset: render, check, preview, stats")
    data = out / "dice_dataset"
    dice = str(REPO / "scenes" / "dice.yaml")
    if cli(["render", dice, "--out", str(data), "--images", "48", "--shard-size", "12", "--workers", "2"]) != 0:
        raise RuntimeError("synthgen render failed")
    if cli(["check", str(data)]) != 0:
        raise RuntimeError(f"synthgen check found problems in {data}")
    cli(["preview", str(data), "--split", "train", "--out", str(out / "dataset_preview.png")])
    cli(["stats", str(data), "--out", str(out / "dataset_stats.png")])
    print("== rendered samples (Blender and Mitsuba, each in its own process)")
    for renderer in ("blender", "mitsuba"):
        args = ["render-preview", str(REPO / "scenes" / "dice.yaml"), "--renderer", renderer,
                "--out", str(out / f"render_{renderer}.png"), "--n", "3"]  # fmt: skip
        if run_in_fresh_process(cli, args) != 0:
            raise RuntimeError(f"synthgen {' '.join(args)} failed")
    print(f"== the tiny PPN trained (at most {train_minutes:g} minutes) on the dataset, evaluated on its val split")
    from train.__main__ import main as train_cli

    run = out / "ppn_tiny_run"
    args = ["ppn", "--data", str(data), "--val", str(data), "--out", str(run), "--config", "tiny", "--epochs", "400",
            "--max-minutes", str(train_minutes), "--batch-size", "8", "--val-every", "0"]  # fmt: skip
    if train_cli(args) != 0:
        raise RuntimeError(f"python -m train {' '.join(args)} failed")
    print(f"   run folder {run}/: log.csv, learning_curve.png, predictions.png, eval/ (JSON + CSV tables)")
    print(f"== done in {time.time() - start:.1f} s; pictures in {out}/")
