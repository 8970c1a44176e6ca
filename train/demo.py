"""The main job on embedded defaults, end to end: what `make demo` runs.

python -m train.demo [--out out/demo] [--train-minutes M] [--marn-minutes M]

Build and check the built-in assets, print the class table, draw their turntable
sheets, sample Eq. 3.12 poses for the dice and animal-toy scenes and draw them, render
a small dice dataset into shards, check it, draw its preview and statistics, render a
few dice samples with each backend (masks drawn beside each image, one renderer per
process), then train the PPN (the two-stage one on a CPU) on the dataset for a few minutes and print its
evaluation tables (and the mean-pose baseline's), train the tiny MARN on the dataset's perturbed
ground truth for a minute or two and print its metrics after each refinement iteration, on
perturbed ground truth and on the PPN's own detections. Every stage is a library call; the
stages and their order are docs/architecture.md, "Flow". It lives in train/ because it
trains: train imports synthgen, never the other way round (docs/architecture.md,
"Module map").
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["main", "run_demo"]

REPO = Path(__file__).resolve().parents[1]


def _train_and_evaluate(data: Path, run: Path, train_minutes: float) -> None:
    """Train the tiny PPN on `data` (its train split) into the run folder `run`, evaluated on its val split.

    The trainer writes run.json, checkpoints/, log.csv, learning_curve.png, predictions.png
    and eval/ (JSON + CSV tables of the model and the mean-pose baseline) and prints the
    tables; SIGTERM saves a checkpoint like Ctrl-C.
    """
    import dataclasses

    import torch

    from train.__main__ import default_size, size_schedule
    from train.run.jobs import TrainJob
    from train.run.run_folder import TrainSettings
    from train.run.threads import apply_threads, default_threads
    from train.run.workflow import train_and_evaluate

    device = "cuda" if torch.cuda.is_available() else "cpu"
    settings = dataclasses.replace(
        TrainSettings(),
        config=default_size("ppn", device),
        epochs=400,
        max_minutes=train_minutes,
        batch_size=8,
        val_every=0,
    )
    settings = dataclasses.replace(settings, **size_schedule(settings.config))
    apply_threads(default_threads(settings.num_workers, renders=False))
    train_and_evaluate(TrainJob(str(data), run, str(data), settings, device=device))


def _train_and_refine(data: Path, ppn_run: Path, run: Path, marn_minutes: float) -> None:
    """Train the tiny MARN on `data`'s perturbed ground truth into `run`, score it on the val split's
    perturbed ground truth (iterations 0..2, written to run/eval/), then refine the PPN run's own
    detections twice (ppn_run/eval/refined/); both print their tables by iteration."""
    import dataclasses

    import torch

    from train.run.jobs import EvalJob, TrainJob
    from train.run.refine_eval import evaluate_detections_refined
    from train.run.run_folder import TrainSettings
    from train.run.workflow import FINAL_REFINE_ITERATIONS, train_and_evaluate

    settings = dataclasses.replace(
        TrainSettings(), config="tiny", epochs=400, max_minutes=marn_minutes, batch_size=4, val_every=0,
        # FlowNetS from scratch here (no weights to load): nothing to keep frozen in a run this short
        method_options={"flow_freeze_epochs": 0},
    )  # fmt: skip
    device = "cuda" if torch.cuda.is_available() else "cpu"
    train_and_evaluate(TrainJob(str(data), run, str(data), settings, "marn", device))
    evaluate_detections_refined(ppn_run, run, FINAL_REFINE_ITERATIONS, EvalJob(str(data), device=device))


def run_demo(out: Path, train_minutes: float = 3.0, marn_minutes: float = 1.5) -> None:
    """Run every stage that exists on the built-in assets and scenes, writing into `out`.

    Args:
        out: output folder (created): sheets, pose pictures, dice_dataset/, render
            previews and the ppn_tiny_run/ run folder.
        train_minutes: wall-clock budget of the PPN training, minutes.
        marn_minutes: wall-clock budget of the MARN training, minutes.

    Raises:
        RuntimeError: a stage failed (render, dataset check); the message names it.
    """
    from synthgen.assets.build import build_builtin_assets
    from synthgen.assets.registry import load_registry
    from synthgen.assets.table import class_table, labelled_meshes, resolve_names
    from synthgen.dataset.pipeline import run_render
    from synthgen.inspect.asset_sheet import turntable_sheet
    from synthgen.inspect.pose_preview import write_pose_preview
    from synthgen.inspect.preview import write_preview
    from synthgen.inspect.render_preview import write_render_preview
    from synthgen.inspect.stats import write_stats
    from synthgen.qa import check_dataset
    from synthgen.render.factory import run_in_fresh_process
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.overrides import with_overrides

    out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    print("== building and checking the built-in assets")
    for line in build_builtin_assets():
        print("  " + line)
    print("== class table")
    registry = load_registry()
    for line in class_table(registry):
        print(line)
    print("== turntable sheets")
    for group, sheet, views in (("die", "die_sheet.png", 6), ("toys", "toys_sheet.png", 5)):
        names = resolve_names(registry, [group])
        is_die = all(registry.get(n).builder == "die" for n in names)
        path = turntable_sheet(labelled_meshes(registry, names), str(out / sheet), views=views, top_and_bottom=is_die)
        print(f"wrote {path} ({len(names)} asset(s), {views} views each)")
    print("== Eq. 3.12 in-view poses")
    for scene in ("dice", "animal_toys"):
        path = write_pose_preview(str(REPO / "scenes" / f"{scene}.yaml"), str(out / f"poses_{scene}.png"), n_images=8)
        print(f"wrote {path}")
    print("== a small dice dataset: render, check, preview, stats")
    data = out / "dice_dataset"
    dice = str(REPO / "scenes" / "dice.yaml")
    config = with_overrides(load_scene_config(dice), images=48, shard_size=12)
    try:
        summary = run_render(config, str(data), workers=2)
    except RuntimeError as exc:
        raise RuntimeError(f"synthgen render {dice} failed: {exc}") from exc
    print(summary.line())
    report = check_dataset(str(data))
    print(report.text())
    if not report.ok:
        raise RuntimeError(f"synthgen check found problems in {data}")
    print(f"wrote {write_preview(str(data), str(out / 'dataset_preview.png'), n=16, split='train')}")
    print(f"wrote {write_stats(str(data), str(out / 'dataset_stats.png'))}")
    print("== rendered samples (Blender and Mitsuba, each in its own process)")
    for renderer in ("blender", "mitsuba"):
        path = run_in_fresh_process(write_render_preview, dice, str(out / f"render_{renderer}.png"), 3, renderer)
        print(f"wrote {path}")
    print(f"== the PPN trained (at most {train_minutes:g} minutes) on the dataset, evaluated on its val split")
    run = out / "ppn_tiny_run"
    _train_and_evaluate(data, run, train_minutes)
    print(f"   run folder {run}/: log.csv, learning_curve.png, predictions.png, eval/ (JSON + CSV tables)")
    print(f"== the tiny MARN trained (at most {marn_minutes:g} minutes) on perturbed ground truth, then refining")
    marn = out / "marn_tiny_run"
    _train_and_refine(data, run, marn, marn_minutes)
    print(f"   run folder {marn}/: eval/refine_tables.md; PPN + MARN: {run}/eval/refined/refine_tables.md")
    print(f"== done in {time.time() - start:.1f} s; pictures in {out}/")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--train-minutes", type=float, default=3.0, help="tiny PPN training budget (default 3)")
    p.add_argument("--marn-minutes", type=float, default=1.5, help="tiny MARN training budget (default 1.5)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of `python -m train.demo`; 0 on success, 2 on a user-fixable error, 130 on Ctrl-C.

    Called as a program (argv None) it first runs itself again once with OMP_WAIT_POLICY=PASSIVE
    unless that is set (train.run.threads.reexec_with_passive_wait), so OpenMP's threads sleep while waiting.
    """
    if argv is None:
        from train.run.threads import reexec_with_passive_wait

        reexec_with_passive_wait("train.demo")  # before torch is imported
    args = _parser().parse_args(argv)
    from synthgen.render.base import RenderError
    from synthgen.scene.config import ConfigError
    from synthgen.scene.poses import PoseSamplingError

    try:
        run_demo(Path(args.out), args.train_minutes, args.marn_minutes)
    except (ConfigError, PoseSamplingError, RenderError, ValueError, KeyError, FileNotFoundError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"demo: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(f"demo: interrupted{': ' + str(exc) if str(exc) else ''}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
