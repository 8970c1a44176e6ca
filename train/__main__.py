"""`python -m train`: train a network on synthgen shards (PPN, MARN, e2e; further methods register in
train/registry.py and get a command of their name), evaluate a run, or draw its predictions.

python -m train ppn --data DIR|URL --val DIR|URL --out RUN [--config tiny|full] [--epochs E]
                    [--max-minutes M] [--device cpu|cuda] [--weights FILE] [--models DIR]
                    [--input-size N] [--rotation quat|6d] [--rot-loss-weight W]
                    [--pose-weights WR,WT] [--sym-early F] [--rotation-head grid|crop] ...
python -m train eval --run RUN --data DIR|URL [--models DIR] [--json FILE] [--split S] [--device cpu|cuda]
                     [--bop-results FILE.csv]
python -m train show --run RUN --data DIR|URL --out PNG [--models DIR] [--n N] [--split S]
python -m train marn --data DIR --val DIR --out RUN [--config tiny|full] [--variant v1..v4] [--update deepim|plain]
                     [--crop zoom|fixed] ...
python -m train eval --run MARN_RUN --data DIR --refine K     (perturbed ground truth refined, iterations 0..K)
python -m train eval --run PPN_RUN --marn MARN_RUN --data DIR --refine K    (PPN's detections refined)
    (both take --json FILE: the report of every iteration 0..K, and --bop-results FILE.csv: the poses after K)
python -m train predict --run RUN [--marn MARN_RUN --refine K] --camera CAMERA.json INPUT --out DIR

Instead of --data, `--online SCENE.yaml` renders the training samples while training
(train.data.streams.OnlineStream; --online-renderer, --online-reuse R, --online-images N, --cache DIR;
--workers N renderer processes); validation still reads --val shards.

`python -m train` runs itself again once with OMP_WAIT_POLICY=PASSIVE when that is not set, so
that OpenMP's threads sleep rather than spin while they wait (train.run.threads); --threads N sets
torch's threads for training (recorded in RUN/run.json "threads").

A finished training run is evaluated at the end (RUN/eval/, RUN/predictions.png) when it has
--val. The BOP models folder is DATA/models for a dataset folder; with shard URLs give --models
once when training: it is recorded in RUN/run.json, so `eval` and `show` find it (their
--models overrides it).

The PPN options (--input-size, --rotation, --rot-loss-weight, --pose-weights, --sym-early,
--rotation-head, --crop-size, --crop-schedule) are
stored in RUN/run.json's "method_config" (train.ppn.method); their defaults are the network and
loss without them. Resuming a run with other values is an error naming them.

Every option either does what its help says or is refused (exit 2, naming the options): e.g.
--val-every N > 0 without --val, --pose-loss or --val-every N > 0 with marn, the PPN crop head's
--crop-size / --crop-schedule without --rotation-head crop, --on-error with --online and no --val,
e2e's --weights with --from-ppn and --config with both --from-ppn and --from-marn.

Library entry points (for scripts): train.run.workflow.train_and_evaluate (what `python -m train ppn` does),
train.run.evaluate_run.evaluate_run (what `eval` does), train.run.visualize.draw_predictions (`show`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

__all__ = ["main"]

PPN_CROP_SIZE = 64  # the PPN crop head's default input side (--crop-size)


def _pose_weights(text: str) -> tuple[float, float]:
    try:
        weights = tuple(float(w) for w in text.split(","))
    except ValueError:
        weights = ()
    if len(weights) != 2 or not all(math.isfinite(w) and w >= 0 for w in weights):
        raise argparse.ArgumentTypeError(f"expected WR,WT: two numbers >= 0 (e.g. 1,1), got {text!r}")
    return weights  # type: ignore[return-value]


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction of the planned steps in [0, 1], got {text!r}")
    return value


def _threads(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a thread count >= 1, got {text!r}")
    return value


def _input_size(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 32 or value % 32:
        raise argparse.ArgumentTypeError(f"expected a multiple of 32 (grid S = N / 32), e.g. 416, got {text!r}")
    return value


def _add_ppn_options(t: argparse.ArgumentParser) -> None:
    """The PPN's method_config options (train.ppn.method, train.ppn.losses.PPNLossOptions)."""
    t.add_argument(
        "--input-size",
        type=_input_size,
        default=None,
        metavar="N",
        help="network input side, a multiple of 32 (grid S = N / 32; default: the --config's, tiny 320, full 416)",
    )
    t.add_argument(
        "--rotation",
        choices=("quat", "6d"),
        default="quat",
        help="rotation output: the method's quaternion (default) or the 6D form of Zhou et al. 2019",
    )
    t.add_argument(
        "--rot-loss-weight",
        type=float,
        default=0.0,
        metavar="W",
        help="weight of a direct rotation loss at object cells, in [0, 1] per cell (default 0: off)",
    )
    t.add_argument(
        "--pose-weights",
        type=_pose_weights,
        default=(1.0, 1.0),
        metavar="WR,WT",
        help="weights of the rotation and translation parts of the disentangled L_pose (default 1,1)",
    )
    t.add_argument(
        "--sym-early",
        type=_fraction,
        default=0.0,
        metavar="F",
        help="for the first F of the planned steps, L_pose's rotation part is symmetric for every "
        "class (default 0: off)",
    )
    t.add_argument(
        "--rotation-head",
        choices=("grid", "crop"),
        default="grid",
        help="where detections take their rotation from: the grid cell (the method's, default) or a small "
        "CNN on a crop around each object, modulo the shape's symmetries plus which one (ours)",
    )
    t.add_argument(
        "--crop-schedule",
        choices=("constant", "run"),
        default=None,
        help="with --rotation-head crop: the crop head's learning rate, the base --lr throughout (a new run's "
        "default; the head only starts to learn after a few hundred steps) or the run's cosine decay; a resumed "
        "run keeps its own",
    )
    t.add_argument(
        "--crop-size",
        type=int,
        default=None,
        metavar="N",
        help=f"with --rotation-head crop: the crop head's input side in pixels, a multiple of 16 "
        f"(default {PPN_CROP_SIZE})",
    )


def _add_marn_options(t: argparse.ArgumentParser) -> None:
    from train.marn.crop_window import WINDOWS
    from train.marn.method import MARNOptions
    from train.marn.network import VARIANTS
    from train.marn.pose_update import POSE_UPDATE_MODES

    d = MARNOptions()
    t.add_argument("--variant", choices=VARIANTS, default=None,
                   help="the ablation: v1 features only, v2 + flow, v3 + one attention map, v4 + N maps "
                   "(default v4, the method's MARN)")  # fmt: skip
    t.add_argument("--update", choices=POSE_UPDATE_MODES, default=None,
                   help="the pose update: DeepIM's disentangled one (default) or the method's literal c + dc, "
                   "t_z + dt_z")  # fmt: skip
    t.add_argument("--crop", choices=WINDOWS, default=None,
                   help="the crop window: the projected box enlarged 1.4x (default) or the method's fixed "
                   "256 px window")  # fmt: skip
    t.add_argument("--crop-size", type=int, default=None, metavar="N",
                   help="the crop side, a multiple of 64 (default: the config's, 64 tiny, 256 full)")  # fmt: skip
    t.add_argument("--crops-per-image", type=int, default=None, metavar="P",
                   help=f"training crops per image (default {d.crops_per_image})")  # fmt: skip
    t.add_argument("--spp", type=int, default=None, help=f"samples per pixel of the crop renders (default {d.spp})")
    t.add_argument("--flow-freeze-epochs", type=int, default=None, metavar="E",
                   help=f"FlowNetS frozen for the first E epochs (default {d.flow_freeze_epochs}, "
                   "the method's)")  # fmt: skip


def _marn_options(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "variant": args.variant, "update": args.update, "window": args.crop, "crop_size": args.crop_size,
        "crops_per_image": args.crops_per_image, "spp": args.spp, "flow_freeze_epochs": args.flow_freeze_epochs,
    }  # fmt: skip


def default_size(command: str, device: str) -> str:
    """The network size a new run gets without --size: for ppn the two-stage "cpu" on a CPU and the
    paper's "full" on a GPU; for marn and e2e TrainSettings' default ("tiny")."""
    from train.run.run_folder import TrainSettings

    if command == "ppn":
        return "cpu" if str(device).startswith("cpu") else "full"
    return TrainSettings().config


# The schedule of the two-stage PPN (--size cpu): a warm-up, and a cosine that keeps a tenth of the rate.
SIZE_SCHEDULES = {"cpu": {"lr_warmup_steps": 50, "lr_final_fraction": 0.1}}


def size_schedule(size: str) -> dict[str, Any]:
    """TrainSettings fields a network size sets for a new run (SIZE_SCHEDULES; none for the others)."""
    return dict(SIZE_SCHEDULES.get(size, {}))


def _default_size_text(command: str) -> str:
    return "cpu without a GPU, full on one" if command == "ppn" else default_size(command, "cpu")


def _ppn_options(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "input_size": args.input_size,
        "rotation": args.rotation,
        "rot_loss_weight": args.rot_loss_weight,
        "pose_weights": list(args.pose_weights),
        "sym_early": args.sym_early,
        "rotation_head": args.rotation_head,
        "crop_size": PPN_CROP_SIZE if args.crop_size is None else args.crop_size,
        "crop_schedule": args.crop_schedule,
    }


def _method_options(args: argparse.Namespace) -> dict[str, Any]:
    """The method options of a training command's flags (TrainSettings.method_options; train.ppn.method and
    train.marn.method OPTION_KEYS, e2e's given --from-ppn, --from-marn and --refine-iterations)."""
    if args.command == "ppn":
        return _ppn_options(args)
    if args.command == "marn":
        return _marn_options(args)
    options = {"from_ppn": args.from_ppn, "from_marn": args.from_marn, "refine_iterations": args.refine_iterations}
    return {k: v for k, v in options.items() if v is not None}


def _train_settings(args: argparse.Namespace) -> Any:
    """The TrainSettings of a training command's flags: its network size's schedule, its method options, --on-error.

    Raises:
        RunError: RUN/run.json exists with other method options (_check_resume_options).
    """
    from train.run.run_folder import TrainSettings

    defaults = TrainSettings()
    settings = dataclasses.replace(
        defaults,
        config=default_size(args.command, args.device) if args.config is None else args.config,
        epochs=args.epochs,
        max_minutes=args.max_minutes,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        num_workers=args.workers,
        weights=args.weights,
        augment=not args.no_augment,
        pose_loss=defaults.pose_loss if args.pose_loss is None else args.pose_loss,
        checkpoint_every=args.checkpoint_every,
        val_every=defaults.val_every if args.val_every is None else args.val_every,
        on_error=defaults.on_error if args.on_error is None else args.on_error,
    )
    options = _method_options(args)
    _check_resume_options(args.out, options, args.command)  # a resumed run keeps its own: refuse others
    return dataclasses.replace(settings, **size_schedule(settings.config), method_options=options)


def _parser() -> argparse.ArgumentParser:
    from train.registry import METHODS

    p = argparse.ArgumentParser(prog="python -m train", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for spec in METHODS.values():
        _add_train_command(sub, spec)
    _add_eval_command(sub)
    _add_predict_command(sub)
    _add_show_command(sub)
    p.command_parsers = dict(sub.choices)  # type: ignore[attr-defined]  # main's usage errors name the command
    return p


def _add_train_command(sub: Any, spec: Any) -> None:
    """`python -m train NAME` of a registered method (train.registry): its data, run and schedule options."""
    from train.run.run_folder import TrainSettings

    defaults = TrainSettings()
    t = sub.add_parser(spec.name, help=spec.summary)
    _add_data_options(t)
    t.add_argument("--out", required=True, help="the run folder; an existing run resumes")
    t.add_argument("--size", "--config", dest="config", choices=spec.configs, default=None,
                   help=f"network size (default {_default_size_text(spec.name)}"
                   + ("; not used with both --from-ppn and --from-marn, whose runs give both parts' configs)"
                      if spec.name == "e2e" else ")"))  # fmt: skip
    t.add_argument("--epochs", type=int, default=defaults.epochs,
                   help=f"passes over the training data planned (default {defaults.epochs})")  # fmt: skip
    t.add_argument("--max-minutes", type=float, default=None,
                   help="wall-clock budget; the schedule is fitted to it")  # fmt: skip
    t.add_argument("--device", default="cuda" if _cuda() else "cpu",
                   help="cpu or cuda (default: cuda when present)")  # fmt: skip
    t.add_argument("--batch-size", type=int, default=defaults.batch_size,
                   help=f"images per step (and rank) (default {defaults.batch_size})")  # fmt: skip
    t.add_argument("--lr", type=float, default=defaults.lr,
                   help=f"Adam's base learning rate, decayed by a cosine (default {defaults.lr:g})")  # fmt: skip
    t.add_argument("--seed", type=int, default=defaults.seed,
                   help=f"initialisation, shard order, shuffling and augmentation "
                   f"(default {defaults.seed})")  # fmt: skip
    t.add_argument("--workers", type=int, default=defaults.num_workers,
                   help="DataLoader workers (with --online: renderer processes)")  # fmt: skip
    t.add_argument("--threads", type=_threads, default=None, metavar="N",
                   help="torch's CPU threads for the training step (default: the cores this process may "
                   "use, less one per --online renderer worker, at least 1; train.run.threads). OpenMP waits "
                   "passively (OMP_WAIT_POLICY=PASSIVE, set by re-running the command once) unless "
                   "OMP_WAIT_POLICY is already set")  # fmt: skip
    t.add_argument("--weights", help="local weights: Darknet .weights (encoder) or a PPN .pt state dict")
    t.add_argument("--models", help="BOP models folder (default: DATA/models; needed once when --data is URLs)")
    t.add_argument("--no-augment", action="store_true",
                   help="no online augmentation of the training images (ppn; marn and e2e read the images "
                   "as stored and never augment them)")  # fmt: skip
    t.add_argument("--pose-loss", choices=("disentangled", "coupled"), default=None,
                   help="PPN's L_pose (ppn, e2e; refused for marn, whose loss is L_ref): rotation and "
                   f"translation parts apart ({defaults.pose_loss}, the default) or Eq. 3.8 as written "
                   "(coupled)")  # fmt: skip
    t.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every, help="steps")
    t.add_argument("--val-every", type=int, default=None, metavar="E",
                   help=f"with --val: validate every E epochs (default {defaults.val_every}; 0: only the final "
                   "evaluation); a marn run takes only 0: a refiner is scored once, after training")  # fmt: skip
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    if spec.name == "ppn":
        _add_ppn_options(t)
    if spec.name == "marn":
        _add_marn_options(t)
    if spec.name == "e2e":
        _add_e2e_options(t)


def _add_data_options(t: argparse.ArgumentParser) -> None:
    """A training command's data: --data or --online (and its options), --on-error, --val."""
    source = t.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", help="training shards: a dataset folder (its train split) or URLs")
    t.add_argument("--on-error", choices=("raise", "skip"), default=None,
                   help="a bad sample or corrupt shard in --data/--val: stop naming shard, key and member "
                   "(raise, the default) or leave it out and log the count each epoch (skip)")  # fmt: skip
    source.add_argument("--online", metavar="SCENE.yaml",
                        help="render the training samples while training from this scene file, on the "
                        "`synthgen render` path (no dataset on disk; --val still reads shards)")  # fmt: skip
    t.add_argument("--online-renderer", choices=("mitsuba", "blender"), default="mitsuba",
                   help="with --online: the renderer of the DataLoader workers (default mitsuba)")  # fmt: skip
    t.add_argument("--online-reuse", type=int, default=0, metavar="R",
                   help="with --online: after each fresh sample, R more drawn from a buffer of recent ones, "
                   "each augmented anew (default 0)")  # fmt: skip
    t.add_argument("--online-images", type=int, default=None, metavar="N",
                   help="with --online: fresh images per epoch (default: the scene's output.images)")  # fmt: skip
    t.add_argument("--cache", metavar="DIR",
                   help="with --online: also keep what is rendered in DIR as complete shards that "
                   "`synthgen check` passes (partial shards are dropped when a worker stops)")  # fmt: skip
    t.add_argument("--val", help="validation shards: a dataset folder (its val split) or URLs")


def _add_e2e_options(t: argparse.ArgumentParser) -> None:
    """e2e's source runs and refinement iterations (train.e2e)."""
    t.add_argument("--from-ppn", metavar="PPN_RUN",
                   help="start PPN from this run (its config and last weights; so no --weights)")  # fmt: skip
    t.add_argument("--from-marn", metavar="MARN_RUN", help="start MARN from this run")
    t.add_argument("--refine-iterations", type=int, default=None, metavar="K",
                   help="MARN iterations at prediction and evaluation (default 2)")  # fmt: skip


def _add_eval_command(sub: Any) -> None:
    """`python -m train eval`: a run scored, or a MARN run's refinement (--refine K)."""
    e = sub.add_parser("eval", help="evaluate a run (and the mean-pose baseline) on a dataset")
    e.add_argument("--run", required=True,
                   help="a run folder: a PPN run (or e2e), or a MARN run with --refine K")  # fmt: skip
    e.add_argument("--data", required=True, help="a dataset folder (its val split when it has one) or URLs")
    e.add_argument("--models", help="BOP models folder (default: DATA/models, else the run's recorded one)")
    e.add_argument("--split", help="the dataset split to evaluate (default: val if present, else all)")
    e.add_argument("--json", metavar="FILE.json",
                   help="also write the model's report as JSON here (and CSV beside it); with --refine the "
                   "report of every iteration 0..K, each named by its \"iteration\" (refine_report.json's "
                   "content; the CSV has an iteration column)")  # fmt: skip
    e.add_argument("--bop-results", metavar="FILE.csv",
                   help="also write every detection as a BOP challenge results CSV (t in mm, s/image); with "
                   "--refine the poses after the last iteration K (with --marn every detection, refined; on a "
                   "MARN run alone every refined ground-truth instance, score 1)")  # fmt: skip
    e.add_argument("--marn", metavar="MARN_RUN",
                   help="with --refine and a PPN --run: refine PPN's detections with this MARN run")  # fmt: skip
    e.add_argument("--refine", type=int, metavar="K",
                   help="a MARN run: refine perturbed ground-truth poses K times and score every "
                   "iteration 0..K (with --marn: PPN's detections)")  # fmt: skip
    e.add_argument("--checkpoint", choices=("best", "last"), default="best",
                   help="the checkpoint of --run (and of --marn) to evaluate; best falls back to last "
                   "(default best)")  # fmt: skip
    e.add_argument("--max-images", type=int, metavar="N", help="evaluate the first N images only")
    e.add_argument("--device", default="cuda" if _cuda() else "cpu", help="cpu or cuda (default: cuda when present)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_predict_command(sub: Any) -> None:
    """`python -m train predict`: a PPN run (and a MARN run) on a user's own images."""
    r = sub.add_parser("predict", help="detect (and refine) objects in your own images, a folder or a video")
    r.add_argument("--run", required=True, help="a PPN run")
    r.add_argument("--marn", metavar="MARN_RUN", help="refine the detections with this MARN run (with --refine)")
    r.add_argument("--refine", type=int, default=0, metavar="K", help="MARN iterations (default 0: PPN alone)")
    r.add_argument("--camera", required=True, help="the images' intrinsics, a BOP camera.json (fx, fy, cx, cy, "
                   "width, height)")  # fmt: skip
    r.add_argument("input", help="an image, a folder of images or a video file")
    r.add_argument("--out", required=True, help="folder for poses/, overlays/, results.csv and summary.json")
    r.add_argument("--models", help="BOP models folder (default: the run's recorded one)")
    r.add_argument("--device", default="cuda" if _cuda() else "cpu", help="cpu or cuda (default: cuda when present)")


def _add_show_command(sub: Any) -> None:
    """`python -m train show`: a run's predictions drawn on dataset images."""
    s = sub.add_parser("show", help="draw a run's predictions (cyan) and the ground truth (red) on dataset images")
    s.add_argument("--run", required=True, help="a run that detects (ppn, e2e)")
    s.add_argument("--data", required=True, help="a dataset folder or URLs")
    s.add_argument("--out", required=True, help="PNG to write")
    s.add_argument("--models", help="BOP models folder (default: DATA/models, else the run's recorded one)")
    s.add_argument("--n", type=int, default=8, help="the first N samples are drawn (default 8)")
    s.add_argument("--split", help="the dataset split to draw from (default: val if present, else all)")
    s.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")


def _flag_conflicts(args: argparse.Namespace) -> str | None:
    """The message for options a command would accept and then drop in this combination, else None."""
    from train.registry import METHODS

    if args.command in METHODS:
        if args.val_every is not None and args.val_every > 0:
            if args.command == "marn":
                return (f"--val-every {args.val_every} is not used with marn: a refiner is not validated while it "
                        "trains; --val scores it once, after training (leave --val-every out or give 0)")  # fmt: skip
            if args.val is None:
                return (f"--val-every {args.val_every} is not used without --val: give --val DIR|URL to "
                        "validate, or leave --val-every out")  # fmt: skip
        if args.command == "marn" and args.pose_loss is not None:
            return "--pose-loss is not used with marn: it is PPN's L_pose (ppn, e2e); MARN's loss is L_ref"
        if args.command == "ppn" and args.rotation_head != "crop":
            given = [flag for flag, value in (("--crop-size", args.crop_size), ("--crop-schedule", args.crop_schedule))
                     if value is not None]  # fmt: skip
            if given:
                return (f"{' and '.join(given)} {'is' if len(given) == 1 else 'are'} not used with --rotation-head "
                        f"{args.rotation_head}: {'it sets' if len(given) == 1 else 'they set'} the crop head; "
                        "give --rotation-head crop")  # fmt: skip
        if args.command == "e2e" and args.from_ppn is not None:
            if args.weights is not None:
                return (f"--weights is not used with e2e --from-ppn: the PPN part starts from {args.from_ppn}'s "
                        "last checkpoint (leave one of them out)")  # fmt: skip
            if args.from_marn is not None and args.config is not None:
                return ("--config is not used with e2e --from-ppn and --from-marn: each part takes its source "
                        "run's config (leave --config out)")  # fmt: skip
        if args.online is not None and args.on_error is not None and args.val is None:
            return ("--on-error is not used with --online and no --val: it applies to shards read from --data "
                    "or --val, and the online samples are rendered, not read")  # fmt: skip
    if args.command == "eval" and args.marn is not None and args.refine is None:
        return "--marn needs --refine K, the number of refinement iterations"
    return None


def _check_resume_options(out: str, options: dict[str, Any], method: str = "ppn") -> None:
    """Raise RunError when RUN/run.json exists with a PPN (MARN, e2e) method_config other than these options.

    For e2e only the options given are compared (a resumed run need not repeat --from-ppn and the like).
    """
    from train.marn import method as marn
    from train.ppn import method as ppn
    from train.run.run_folder import RUN_JSON, RunError, read_run_json

    if not (Path(out) / RUN_JSON).exists():
        return
    meta = read_run_json(out)
    if meta["method"] != method:
        return  # the loop names the method mismatch
    if method == "e2e":
        changes = _e2e_changes(meta["method_config"], options)
    else:
        changes = {"ppn": ppn.config_changes, "marn": marn.config_changes}[method](meta["method_config"], options)
    if changes:
        raise RunError(
            f"{Path(out) / RUN_JSON}: this run was started with other {method.upper()} options "
            f"({'; '.join(changes)}); resume with the same options or give a new --out"
        )


def _e2e_changes(config: dict[str, Any], options: dict[str, Any]) -> list[str]:
    """The given e2e options (--from-ppn, --from-marn, --refine-iterations) a stored method_config differs from."""
    init = config.get("init") or {}
    stored = {"from_ppn": init.get("ppn"), "from_marn": init.get("marn"),
              "refine_iterations": config.get("refine_iterations")}  # fmt: skip
    changes = []
    for key, value in options.items():
        if key == "refine_iterations":
            same = stored[key] is not None and int(stored[key]) == int(value)
        else:  # a run folder: the same folder however it is spelt
            same = stored[key] is not None and Path(stored[key]).resolve() == Path(value).resolve()
        if not same:
            changes.append(f"{key}: {stored[key]!r} -> {value!r}")
    return changes


def _training_data(args: argparse.Namespace) -> Any:
    """--data as given, or with --online a train.data.streams.OnlineSource of the --online-* options and --cache.

    Raises:
        RunError: an --online-* option or --cache without --online, or a negative count.
    """
    from train.data.streams import OnlineSource
    from train.run.run_folder import RunError

    online_only = {"--online-renderer": args.online_renderer != "mitsuba", "--online-reuse": args.online_reuse != 0,
                   "--online-images": args.online_images is not None, "--cache": args.cache is not None}  # fmt: skip
    if args.online is None:
        given = [name for name, set_ in online_only.items() if set_]
        if given:
            raise RunError(f"{', '.join(given)} only apply with --online SCENE.yaml, not with --data")
        return args.data
    if args.online_reuse < 0:
        raise RunError(f"--online-reuse {args.online_reuse}: expected an integer >= 0")
    if args.online_images is not None and args.online_images < 1:
        raise RunError(f"--online-images {args.online_images}: expected an integer >= 1")
    return OnlineSource(  # the absolute path: the scene's recorded source, hence its config hash, is that string
        str(Path(args.online).resolve()),
        args.online_images,
        renderer=args.online_renderer,
        reuse=args.online_reuse,
        cache=args.cache,
    )


def _train(args: argparse.Namespace) -> None:
    """`python -m train ppn|marn|e2e ...`: the threads, the settings and the job, then train_and_evaluate."""
    from train.run.jobs import TrainJob
    from train.run.threads import apply_threads, default_threads
    from train.run.workflow import train_and_evaluate

    apply_threads(default_threads(args.workers, args.online is not None) if args.threads is None else args.threads)
    settings = _train_settings(args)
    job = TrainJob(_training_data(args), args.out, args.val, settings, args.command, args.device, args.models)
    train_and_evaluate(job, progress=not args.no_progress)


def _evaluate(args: argparse.Namespace) -> None:
    """`python -m train eval ...`: a run scored, or (--refine K) a MARN run's refinement, of its own or PPN's poses."""
    from train.run.jobs import EvalJob

    job = EvalJob(
        args.data, split=args.split, device=args.device, checkpoint=args.checkpoint, models=args.models,
        max_images=args.max_images, json_path=args.json, bop_results=args.bop_results,
    )  # fmt: skip
    progress = not args.no_progress
    if args.marn is not None:
        from train.run.refine_eval import evaluate_detections_refined

        evaluate_detections_refined(args.run, args.marn, args.refine, job, progress=progress)
    elif args.refine is not None:
        from train.run.refine_eval import evaluate_refinement_run

        evaluate_refinement_run(args.run, args.refine, job, progress=progress)
    else:
        from train.run.evaluate_run import evaluate_run

        evaluate_run(args.run, job, progress=progress)


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def main(argv: list[str] | None = None) -> int:
    """Run the CLI (module docstring); returns the exit status (0, 2 on a usage error, 130 when interrupted).

    Called as a program (argv None: `python -m train`, `synthgen-train`) it first runs itself again
    once with OMP_WAIT_POLICY=PASSIVE unless that is set (train.run.threads.reexec_with_passive_wait).
    """
    if argv is None:
        from train.run.threads import reexec_with_passive_wait

        reexec_with_passive_wait("train")  # before torch is imported
    parser = _parser()
    parsers = parser.command_parsers  # type: ignore[attr-defined]
    args = parser.parse_args(argv)
    from train.registry import METHODS
    from train.run.run_folder import RunError

    conflict = _flag_conflicts(args)
    if conflict is not None:
        parsers[args.command].error(conflict)  # argparse's usage line and exit status 2
    try:
        if args.command in METHODS:
            _train(args)
        elif args.command == "predict":
            from train.run.predict import predict

            predict(args.run, args.input, args.camera, args.out, args.marn, args.refine, args.device, args.models)
        elif args.command == "show":
            from train.run.jobs import EvalJob
            from train.run.visualize import draw_predictions

            job = EvalJob(args.data, split=args.split, device=args.device, models=args.models)
            print(draw_predictions(args.run, job, args.out, args.n))
        else:
            _evaluate(args)
    except KeyboardInterrupt:
        return 130
    except (RunError, FileNotFoundError, ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
