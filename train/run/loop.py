"""The generic training loop: Adam, schedule, time budget, checkpoints, exact resume, CSV log, validation.

The network comes from a registered method (train.registry: PPN today; further methods register
in train/registry.py): the loop asks it for targets, loss terms and log values and checkpoints its
state, and knows nothing else about it. The run folder (settings, run.json, checkpoints, the
models folder) is train.run.run_folder's; the final evaluation of a finished run (RUN/eval/,
RUN/predictions.png) is the caller's (train.run.workflow.train_and_evaluate), not the loop's.

Resume is exact: everything the next step depends on is a function of (seed, epoch, batch
position) or is in the checkpoint, so a run stopped and resumed reaches the same weights as one
that never stopped (tested). `--max-minutes` fixes the planned number of steps from the measured
step time early on, stores it, and from then on the schedule (the late phase, e.g. PPN's lambda
switch of the confidence loss, and the learning-rate decay) depends on the step only. SIGINT
(Ctrl-C) and SIGTERM (a scheduler stopping the job) save a checkpoint and raise
KeyboardInterrupt; the same command resumes.

Under torchrun (`python -m torch.distributed.run --nproc_per_node N -m train ppn ...`) the
loop runs on N ranks (train.run.distributed): the model is wrapped in DistributedDataParallel for
the training step, `batch_size` is per rank (a step trains on N * batch_size images), each rank
reads its own shards (train.data.streams), an epoch ends on every rank when the first one runs out of
full batches, the --max-minutes plan and the stop are rank 0's decisions, and rank 0 alone
writes run.json, the checkpoints and log.csv and validates while the others wait. A resume
needs the same number of ranks (run.json "world_size"); all ranks load the same checkpoint.

run.json records the process's torch threads ("threads", train.run.threads) and "step_timing", this
session's steps after its first (worker start-up): "seconds_per_step_mean" and
"seconds_per_step_median", from asking the loader for a batch to the end of the optimiser step
(logging, checkpoints and validation left out), and "data_wait_share", the part of that time spent
waiting for the batch; rewritten with every checkpoint.

RUN/log.csv columns: kind ("train" or "val"), step, epoch, elapsed_s, images, loss (the total),
then the method's log_fields (PPN: pose_mm, conf), lr, late, then the validation metrics
(add_s_10pct, add_s_auc, add_auc, proj2d_5px, class_acc; percent). RUN/tensorboard/ has the same
rows as TensorBoard scalars, with samples/s, and the learning curve as an image (train.run.tensorboard_log).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from synthgen.core.files import atomic_open
from synthgen.core.processes import sigterm_as_interrupt  # the one SIGTERM rule of render and train
from train.data.objects import load_object_set
from train.data.pose_stats import PoseStatistics, pose_statistics
from train.data.streams import OnlineSource, ShardStream, make_loader
from train.data.transforms import InputResize
from train.evaluation.evaluate import evaluate_model
from train.evaluation.metrics import build_report
from train.evaluation.plot import plot_heads, plot_learning_curve
from train.method import Method, MethodContext, StepInfo
from train.registry import get_method
from train.run.distributed import Session, Trace, batches_on_every_rank, session, swapped_model
from train.run.run_folder import (
    RUN_JSON,
    RunError,
    TrainSettings,
    checkpoint_path,
    load_checkpoint,
    load_method_state,
    models_folder,
    read_run_json,
    resolve_device,
    resolve_split,
    restore_rng_state,
    save_checkpoint,
    write_run_json,
)
from train.run.tensorboard_log import RunEvents

__all__ = [
    "REPLAN_AT",
    "VAL_FIELDS",
    "StepTimes",
    "budget_plan",
    "log_fields",
    "method_loader_kwargs",
    "sigterm_as_interrupt",
    "train_run",
]

TRAIN_HEAD = ("kind", "step", "epoch", "elapsed_s", "images", "loss")
SCHEDULE_FIELDS = ("lr", "late")
REPLAN_AT = 0.2  # --max-minutes: the second plan of the steps, at this fraction of the budget
VAL_FIELDS = ("add_s_10pct", "add_s_auc", "add_auc", "proj2d_5px", "class_acc")


def log_fields(method: Method) -> tuple[str, ...]:
    """The columns of RUN/log.csv for a method (module docstring)."""
    return (*TRAIN_HEAD, *method.log_fields, *SCHEDULE_FIELDS, *VAL_FIELDS)


def _scan_instances(source: str, split: str | None) -> tuple[list[tuple[int, np.ndarray, np.ndarray]], int, int]:
    """(obj_id, R, t) of every training instance, the sample count and the most instances in one sample.

    Local shards are read without decoding images (gt.json only).
    """
    from synthgen.dataset import bop_io
    from synthgen.dataset.shards import iter_shard

    instances: list[tuple[int, np.ndarray, np.ndarray]] = []
    samples = most = 0
    stream = ShardStream(source, split=split, shuffle_shards=False, rank=0, world_size=1)
    for shard in stream.shards:
        if Path(shard).is_file():
            for key, fields in iter_shard(shard):
                if "gt.json" not in fields:
                    raise RunError(f"{shard}:{key}: no gt.json member; not a bop-webdataset training shard")
                gts = json.loads(fields["gt.json"])
                for gt in gts:
                    R, t = bop_io.pose_from_bop(gt["cam_R_m2c"], gt["cam_t_m2c"])
                    instances.append((int(gt["obj_id"]), R, t))
                samples, most = samples + 1, max(most, len(gts))
        else:
            one = ShardStream([shard], shuffle_shards=False, max_objects=64, rank=0, world_size=1)
            for sample in one:
                real = np.flatnonzero(sample["valid"].numpy())
                for i in real:
                    R, t = sample["R"][i].double().numpy(), sample["t"][i].double().numpy()
                    instances.append((int(sample["obj_ids"][i]), R, t))
                samples, most = samples + 1, max(most, len(real))
    return instances, samples, most


def _input_focal(source: str, split: str | None, size: int | None) -> float:
    """sqrt(f_x f_y) of the first training sample's K after the resize to the network input (None: as stored)."""
    resize = None if size is None else InputResize(size)
    stream = ShardStream(source, split=split, shuffle_shards=False, transform=resize, rank=0, world_size=1)
    K = next(iter(stream))["K"]
    return float((K[0, 0] * K[1, 1]).sqrt())


ONLINE_POSE_SAMPLES = 256  # specs drawn (not rendered) for an online run's pose statistics


def _online_start(
    config: Any, first_shard: int, images: int, size: int | None
) -> tuple[list[tuple[int, np.ndarray, np.ndarray]], float]:
    """An online run's training instances and input focal, from the first epoch's SceneSpecs (no render).

    The first min(ONLINE_POSE_SAMPLES, `images`) samples of epoch 0 of the scene `config`, with their
    augmentation applied to K and the poses (synthgen.dataset.online.spec_instances), stand in for a
    scan of the training shards; the focal is sqrt(f_x f_y) of the first one's K after the resize to
    the input.
    """
    from synthgen.dataset.online import online_seed_path, spec_instances

    size_k = config.output.shard_size
    paths = [online_seed_path(first_shard, 0, n, images, size_k) for n in range(min(ONLINE_POSE_SAMPLES, images))]
    instances, cameras = spec_instances(config, paths)
    K = cameras[0]
    if size is not None:
        blank = np.zeros((config.camera.height, config.camera.width, 3), np.uint8)
        K = InputResize(size)({"image": blank, "K": K, "depth": None, "masks": None, "masks_visib": None})["K"]
    return instances, float(np.sqrt(K[0, 0] * K[1, 1]))


def online_record(online: OnlineSource, config: Any) -> dict[str, Any]:
    """run.json's "online": what decides an online run's training samples (a resume must match it).

    `config` is the source's scene config (synthgen.dataset.online.load_online_config).
    """
    from synthgen.dataset.online import config_hash

    return {
        "scene": str(Path(online.scene).resolve()),
        "config_hash": config_hash(config),
        "renderer": online.renderer,
        "reuse": online.reuse,
        "cache": None if online.cache is None else str(Path(online.cache).resolve()),
        "first_shard": online.first_shard,
        "epoch_images": config.output.images if online.epoch_images is None else online.epoch_images,
    }


def _online_changes(old: dict[str, Any] | None, new: dict[str, Any] | None) -> list[str]:
    """One "field: old -> new" per online setting that differs (a run on shards has none: None)."""
    if old == new:
        return []
    if old is None or new is None:
        return [f"online: {'--data' if old is None else '--online'} -> {'--data' if new is None else '--online'}"]
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def method_loader_kwargs(net: Method, settings: TrainSettings, train: bool) -> dict[str, Any]:
    """make_loader's arguments for a method's training (train=True) or evaluation loader.

    The run's loader_kwargs with the method's input size and sample hook; a method that reads
    images as stored (input_size None) gets no augmentation (OnlineAugment resizes to a square).
    """
    kwargs = settings.loader_kwargs(train)
    kwargs["augment"] = kwargs["augment"] and net.input_size is not None
    return {**kwargs, "input_size": net.input_size, "sample_hook": net.sample_hook(train)}


def budget_plan(step: int, per_step_s: float, elapsed_s: float, budget_s: float, first: bool) -> int:
    """The steps a --max-minutes run plans: `step` plus what fits in the rest of the budget.

    The first plan (from steps 5 to 25, no validation among them) keeps 15% of the budget for the
    validations; the second (`first` False: its step time has the validations in it) keeps 3% for the
    final checkpoint. At least one more step.
    """
    remaining = (0.85 if first else 0.97) * budget_s - elapsed_s
    return step + max(1, int(remaining / max(per_step_s, 1e-9)))


def _optimiser(net: Method, model: torch.nn.Module, settings: TrainSettings) -> torch.optim.Adam:
    """Adam over the method's parameter groups, each group carrying its "name" and "schedule".

    Raises:
        RunError: the groups leave out or repeat one of the model's parameters (a method bug).
    """
    groups = net.parameter_groups()
    grouped = [id(p) for g in groups for p in g.params]
    if len(grouped) != len(set(grouped)) or set(grouped) != {id(p) for p in model.parameters()}:
        raise RunError(
            f"{net.name}: parameter_groups() must list each of the model's parameters exactly once "
            f"(groups {[g.name for g in groups]})"
        )
    return torch.optim.Adam(
        [{"params": list(g.params), "name": g.name, "schedule": g.schedule} for g in groups],
        lr=settings.lr,
        weight_decay=settings.weight_decay,
    )


def _load_optimiser(optimiser: torch.optim.Optimizer, state: dict[str, Any], path: Path) -> None:
    """Restore the optimiser of a checkpoint whose run had the same parameter groups.

    Raises:
        RunError: the groups differ (e.g. a run started with one schedule for all, resumed with
            another), naming the checkpoint and both sets of groups.
    """
    saved = [g.get("name", "?") for g in state["param_groups"]]
    mine = [g["name"] for g in optimiser.param_groups]
    sizes = [len(g["params"]) for g in state["param_groups"]], [len(g["params"]) for g in optimiser.param_groups]
    if len(saved) != len(mine) or sizes[0] != sizes[1]:
        raise RunError(
            f"{path}: the checkpoint's optimiser has parameter groups {saved}, this run has {mine}; "
            "resume with the options the run was started with (RUN/run.json, method_config)"
        )
    optimiser.load_state_dict(state)
    for group, name in zip(optimiser.param_groups, mine, strict=True):  # old checkpoints: no name key
        group.setdefault("name", name)
        group.setdefault("schedule", "cosine")


def _lr_at(step: int, planned: int, settings: TrainSettings) -> float:
    """The learning rate at a step: a linear warm-up (see below), then a cosine down to lr * lr_final_fraction."""
    progress = min(1.0, step / max(planned, 1))
    floor = settings.lr_final_fraction
    # The warm-up lasts lr_warmup_steps, at most a tenth of the planned steps (a short run still trains).
    length = min(settings.lr_warmup_steps, 0.1 * planned)
    warmup = min(1.0, (step + 1) / length) if length >= 1 else 1.0
    return warmup * settings.lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))


class StepTimes:
    """Wall time of each training step and the part of it spent waiting for its batch (module docstring)."""

    def __init__(self) -> None:
        self.steps: list[float] = []
        self.waits: list[float] = []
        self._mark = time.perf_counter()
        self._first = True

    def resume(self) -> None:
        """From now on the next batch is being waited for (before asking the loader)."""
        self._mark = time.perf_counter()

    def step_done(self, arrived: float) -> None:
        """A step whose batch arrived at `arrived` (time.perf_counter) ended now; the first one is left out."""
        if self._first:
            self._first = False
            return
        self.steps.append(time.perf_counter() - self._mark)
        self.waits.append(arrived - self._mark)

    def summary(self) -> dict[str, float | int] | None:
        """run.json's "step_timing" (module docstring); None before two steps."""
        if not self.steps:
            return None
        return {
            "steps": len(self.steps),
            "seconds_per_step_mean": float(np.mean(self.steps)),
            "seconds_per_step_median": float(np.median(self.steps)),
            "data_wait_share": float(sum(self.waits) / max(sum(self.steps), 1e-12)),
        }


@dataclass
class _State:
    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    planned_steps: int = 0
    elapsed_s: float = 0.0
    best_auc: float = -1.0


def train_run(
    data: str | OnlineSource,
    val: str | None,
    out: str | Path,
    settings: TrainSettings | None = None,
    device: str | torch.device = "cpu",
    models: str | Path | None = None,
    progress: bool = True,
    stop_after_steps: int | None = None,
    log: Callable[[str], None] = print,
    method: str = "ppn",
) -> dict[str, Any]:
    """Train (or resume) a run of `method` in `out` (module docstring); no final evaluation.

    Args:
        data: training shards: a dataset folder (its "train" split when it has one) or URLs; or an
            train.data.streams.OnlineSource: samples rendered while training (train.data.streams.OnlineStream), no
            shards read; pose statistics from the scene's specs, the models folder written to
            RUN/models (or the cache's DIR/models), run.json "online" records the settings.
        val: validation shards: a dataset folder (its "val" split when it has one) or URLs; None: no validation.
        out: the run folder; an existing run with the same method and settings resumes.
        settings: TrainSettings (default: TrainSettings()). device: "cpu" or "cuda[:i]".
        models: BOP models folder (default: DATA/models for a dataset folder; on resume, the
            run's recorded one; train.run.run_folder.models_folder).
        stop_after_steps: stop (with a checkpoint) after this many steps in total, as if interrupted.
        log: where progress lines go.
        method: a train.registry name ("ppn").

    Returns:
        {"step": steps done, "stopped": True when stop_after_steps ended it before the plan}.

    Under torchrun it trains on every rank (module docstring; "cuda" becomes cuda:LOCAL_RANK); the
    process group is started here unless the caller started it.

    Raises:
        RunError: a run folder with another method, other settings or another number of ranks, no
            models, no CUDA, fewer shards than ranks; the message says what to do.
        ValueError: an unknown method, listing the known ones.
        KeyboardInterrupt: SIGINT or SIGTERM, after the checkpoint is saved.
    """
    with session(device) as run, RunEvents(out, enabled=run.is_main) as events:  # closed on every exit
        return _train_run(
            data, val, out, settings, device, models, progress, stop_after_steps, log, method, run, events
        )


def _train_run(
    data: str | OnlineSource,
    val: str | None,
    out: str | Path,
    settings: TrainSettings | None,
    device: str | torch.device,
    models: str | Path | None,
    progress: bool,
    stop_after_steps: int | None,
    log: Callable[[str], None],
    method: str,
    run: Session,
    events: RunEvents,
) -> dict[str, Any]:
    spec = get_method(method)
    settings = TrainSettings() if settings is None else settings
    out = Path(out)
    dev = resolve_device(run.device(device))
    if not run.is_main:  # one voice: rank 0 logs and shows progress
        log, progress = _quiet, False
    torch.manual_seed(settings.seed)
    online = data if isinstance(data, OnlineSource) else None
    online_config, online_meta = None, None
    if online is not None:
        from synthgen.dataset.online import load_online_config

        online_config = load_online_config(online.scene, online.renderer)
        online_meta = online_record(online, online_config)
    where = str(online) if online is not None else f"--data {data}"  # how errors name the training data
    train_split = None if online is not None else resolve_split(data, "train")
    val_split = resolve_split(val, "val") if val else None
    meta_path = out / RUN_JSON
    last_path = checkpoint_path(out, "last")
    if meta_path.exists():
        meta = read_run_json(out)
        if meta["method"] != spec.name:
            raise RunError(
                f"{meta_path}: this run trains method {meta['method']!r}, not {spec.name!r}; "
                f"resume it with `python -m train {meta['method']}` or give a new --out"
            )
        diff = settings.changes_from(meta["settings"])
        online_diff = _online_changes(meta.get("online"), online_meta)
        if online_diff:
            raise RunError(
                f"{meta_path}: this run was started with other online settings ({'; '.join(online_diff)}); "
                "resume with the same --online, --online-renderer, --online-reuse, --online-images and --cache "
                "(or --data), or give a new --out"
            )
        if diff:
            raise RunError(
                f"{meta_path}: this run was started with other settings ({'; '.join(diff)}); "
                "resume with the same settings or give a new --out"
            )
        if int(meta.get("world_size", 1)) != run.world_size:
            raise RunError(
                f"{meta_path}: this run was trained on {meta.get('world_size', 1)} process(es), not "
                f"{run.world_size}; resume it with `torchrun --nproc_per_node {meta.get('world_size', 1)}` "
                "(or without torchrun for 1) or give a new --out"
            )
        models_dir = models_folder(models, None if online is not None else data, meta)
        objects = load_object_set(models_dir, meta["obj_ids"], settings.eval_points, settings.seed)
        stats = PoseStatistics.from_json(meta["pose_statistics"])
        config = meta["method_config"]
        n_train = int(meta["train_samples"])
        stored_workers = int(meta["settings"].get("num_workers", settings.num_workers))
        meta["settings"] = dataclasses.asdict(settings)
        meta["models"] = str(models_dir)
    else:
        size = spec.input_size(spec.new_config(settings, 1))
        if online is not None:
            from synthgen.dataset.online import write_models

            if models is None:
                write_models(online.cache or out, online_config)  # the cache's DIR/models, else RUN/models
            models_dir = models_folder(models, online.cache or out)
            images = int(online_meta["epoch_images"])
            instances, focal = _online_start(online_config, online.first_shard, images, size)
            n_train = images * (online.reuse + 1)
            most = online_config.objects.count[1]
        else:
            models_dir = models_folder(models, data)
            instances, n_train, most = _scan_instances(data, train_split)
            focal = _input_focal(data, train_split, size)
        if n_train < settings.batch_size * run.world_size:
            raise RunError(
                f"{where}: {n_train} training samples, fewer than one batch of {settings.batch_size} "
                f"on each of {run.world_size} rank(s)"
            )
        stats = pose_statistics(instances, focal)
        objects = load_object_set(models_dir, sorted(stats.counts), settings.eval_points, settings.seed)
        config = spec.new_config(settings, len(objects))
        meta = {
            "settings": dataclasses.asdict(settings),
            "method": spec.name,
            "method_config": config,
            "obj_ids": objects.obj_ids,
            "class_names": objects.names,
            "pose_statistics": stats.to_json(),
            "train_samples": n_train,
            "max_objects": max(8, most),
            "data": None if online is not None else str(data),
            "online": online_meta,
            "val": None if val is None else str(val),
            "models": str(models_dir),
            "torch": torch.__version__,
            "world_size": run.world_size,
        }
        out.mkdir(parents=True, exist_ok=True)
    if run.distributed and online is None:  # online images are dealt one by one: any number of ranks
        shards = len(ShardStream(data, split=train_split, shuffle_shards=False, rank=0, world_size=1).shards)
        if shards < run.world_size:
            raise RunError(
                f"--data {data}: {shards} training shard(s) for {run.world_size} ranks; every rank reads whole "
                "shards, so render with a smaller shard_size or use fewer processes"
            )
    max_objects = int(meta["max_objects"])
    net = spec.build(config, MethodContext(settings, objects, stats, dev, str(models_dir)))
    model = net.model
    optimiser = _optimiser(net, model, settings)
    state = _State()
    steps_per_epoch = n_train // (settings.batch_size * run.world_size)
    ckpt: dict[str, Any] = {}
    if last_path.exists():
        ckpt = load_checkpoint(last_path, dev)
        load_method_state(net, ckpt["model"], last_path)  # a mismatch lists the keys and shapes
        if "rng" in ckpt:  # the global RNGs where the stopped run left them (crop jitter draws from torch's)
            restore_rng_state(ckpt["rng"])
        _load_optimiser(optimiser, ckpt["optimiser"], last_path)
        state = _State(**ckpt["state"])
        if "planned_fixed_by_time" not in meta:  # --epochs may change on resume
            state.planned_steps = settings.epochs * steps_per_epoch
        if online is not None and state.batch_in_epoch and stored_workers != settings.num_workers:
            # The online stream skips by index arithmetic over the workers that made the batches.
            raise RunError(
                f"{meta_path}: this online run stopped in the middle of epoch {state.epoch} with --workers "
                f"{stored_workers}; resume it with --workers {stored_workers} (the batches already trained on "
                "are skipped by worker), or give a new --out"
            )
        log(f"resuming {out} at step {state.step} (epoch {state.epoch}, batch {state.batch_in_epoch})")
    else:
        if settings.weights:
            log(net.load_weights(settings.weights))
        started = net.initialise_new_run()
        if started:
            log(started)
        state.planned_steps = settings.epochs * steps_per_epoch
    run.barrier()  # every rank has read the run folder before rank 0 writes to it
    events.resume(state.step)  # TensorBoard drops an earlier session's events after the checkpoint
    meta["threads"] = torch.get_num_threads()
    meta.pop("step_timing", None)  # a resumed run's is this session's
    fields = log_fields(net)
    log_path = out / "log.csv"
    if run.is_main:
        write_run_json(out, meta)
        _truncate_log(log_path, state.step, fields)
    ddp = run.wrap(model, dev)  # None alone; the training step runs through it
    trace = Trace(run)
    loader = make_loader(data, split=train_split, max_objects=max_objects, **method_loader_kwargs(net, settings, True))
    val_loader = None
    if val and net.detects:  # a refiner (MARN) has no detections to validate: it is evaluated at the end
        val_loader = make_loader(
            val, split=val_split, max_objects=max_objects, **method_loader_kwargs(net, settings, False)
        )
    budget_s = None if settings.max_minutes is None else 60.0 * settings.max_minutes
    planned_fixed = "planned_fixed_by_time" in meta
    start = time.monotonic() - state.elapsed_s
    window: list[dict[str, float]] = list(ckpt.get("log_window", []))
    interrupted = False
    times = StepTimes()
    window_clock = {"since": time.monotonic(), "step": state.step}  # samples_per_s: validation time left out

    def save(path: Path = last_path) -> None:
        state.elapsed_s = time.monotonic() - start
        if not run.is_main:
            return
        timing = times.summary()
        if timing is not None:
            meta["step_timing"] = timing
            write_run_json(out, meta)
        trace.saved(state.step, path)
        save_checkpoint(
            path,
            {
                "model": net.state_dict(),
                "optimiser": optimiser.state_dict(),
                "state": dataclasses.asdict(state),
                "log_window": list(window),
            },  # the log window too, so a resumed run logs exactly what an uninterrupted one does
        )

    def validate() -> None:
        if val_loader is None:
            return
        if not run.is_main:
            run.barrier()  # rank 0 validates
            return
        validation_from = time.monotonic()
        model.eval()
        records, _ = evaluate_model(
            net, val_loader, objects, stats, max_images=settings.max_val_images, progress=False, baseline=False
        )
        model.train()
        row = build_report(records)["overall"]["class_mean"]
        _append_log(log_path, fields, {
            "kind": "val", "step": state.step, "epoch": state.epoch, "elapsed_s": round(time.monotonic() - start, 1),
            "images": "", **{k: row.get(k) for k in VAL_FIELDS},
        })  # fmt: skip
        events.validation(state.step, {k: row.get(k) for k in VAL_FIELDS})
        log(
            f"val step {state.step}: ADD(-S) {row['add_s_10pct']:.1f}  AUC {row['add_s_auc']:.1f}  "
            f"2D-Proj {row['proj2d_5px']:.1f}"
        )
        if row["add_s_auc"] > state.best_auc:
            state.best_auc = row["add_s_auc"]
            save(checkpoint_path(out, "best"))
        window_clock["since"] += time.monotonic() - validation_from
        run.barrier()

    model.train()
    bar = tqdm(total=state.planned_steps, initial=state.step, desc=f"train {net.label}", unit="step",
               disable=not progress, dynamic_ncols=True)  # fmt: skip
    timing_from: tuple[int, float] | None = None
    replans = 1  # the plan after REPLAN_AT of the budget
    try:
        with sigterm_as_interrupt():
            while state.step < state.planned_steps:
                loader.dataset.set_epoch(state.epoch)
                # ShardStream: read and discard the batches already trained on; OnlineStream skips
                # them by index arithmetic, without rendering them (seen counts them either way).
                skip = loader.dataset.skip_batches(state.batch_in_epoch, settings.batch_size, loader.num_workers)
                seen = state.batch_in_epoch - skip
                times.resume()
                for batch in batches_on_every_rank(loader, run):
                    arrived = time.perf_counter()
                    seen += 1
                    if skip:
                        skip -= 1
                        times.resume()
                        continue
                    if state.step >= state.planned_steps:
                        break
                    lr = _lr_at(state.step, state.planned_steps, settings)
                    for group in optimiser.param_groups:
                        group["lr"] = settings.lr if group["schedule"] == "constant" else lr
                    late = state.step >= settings.late_conf_fraction * state.planned_steps
                    trace.batch(state.step, state.epoch, batch["key"])
                    targets = net.targets(batch)
                    with swapped_model(net, ddp):
                        terms = net.loss_terms(
                            batch, targets, StepInfo(state.step, state.planned_steps, late, state.epoch)
                        )
                    optimiser.zero_grad(set_to_none=True)
                    terms["total"].backward()
                    optimiser.step()
                    times.step_done(arrived)
                    state.step += 1
                    state.batch_in_epoch += 1
                    bar.update(1)
                    window.append({k: float(v.detach()) for k, v in terms.items()})
                    if state.step % settings.log_every == 0:
                        mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                        window.clear()
                        values = net.log_values(mean)
                        if run.is_main:  # rank 0's losses (its own batches; DDP averages the gradients only)
                            _append_log(log_path, fields, {
                                "kind": "train", "step": state.step, "epoch": state.epoch,
                                "elapsed_s": round(time.monotonic() - start, 1),
                                "images": state.step * settings.batch_size * run.world_size,
                                "loss": mean["total"], **values, "lr": lr, "late": int(late),
                            })  # fmt: skip
                            now = time.monotonic()
                            images = (state.step - window_clock["step"]) * settings.batch_size * run.world_size
                            per_s = images / max(now - window_clock["since"], 1e-9)
                            events.train_row(state.step, {"loss": mean["total"], **values}, lr, per_s)
                            window_clock.update(since=now, step=state.step)
                        bar.set_postfix(loss=f"{mean['total']:.3f}", **{k: f"{v:.4g}" for k, v in values.items()})
                    if budget_s is not None and not planned_fixed:
                        # Plan the steps from the step time measured after a warm-up (steps 5 to 25,
                        # keeping 15% of the budget for the validations), then once more when a fifth
                        # of the budget is spent and 20 steps after the first plan, from the mean step
                        # time since step 5 with the validations in it: the first steps run slower than
                        # the steady state, and a plan from them alone left a quarter of a 15-minute
                        # budget unused.
                        elapsed = time.monotonic() - start
                        if state.step == 5:
                            timing_from = (state.step, time.monotonic())
                        elif timing_from is not None and (
                            state.step == timing_from[0] + 20
                            or (replans and elapsed > REPLAN_AT * budget_s and state.step >= timing_from[0] + 40)
                        ):
                            first = state.step == timing_from[0] + 20
                            per_step = (time.monotonic() - timing_from[1]) / (state.step - timing_from[0])
                            planned = budget_plan(state.step, per_step, elapsed, budget_s, first)
                            # Rank 0's plan on every rank: the schedule must agree.
                            state.planned_steps = run.broadcast_int(min(settings.epochs * steps_per_epoch, planned))
                            meta["planned_fixed_by_time"] = state.planned_steps
                            if run.is_main:
                                write_run_json(out, meta)
                            replans -= 0 if first else 1
                            planned_fixed = replans == 0
                            bar.total = state.planned_steps
                            log(
                                f"--max-minutes {settings.max_minutes}: {per_step:.2f} s/step "
                                f"-> {state.planned_steps} steps"
                            )
                    if state.step % settings.checkpoint_every == 0:
                        save()
                    if stop_after_steps is not None and state.step >= stop_after_steps:
                        raise _Stop
                    if budget_s is not None and run.any_rank(time.monotonic() - start > budget_s):
                        log(f"--max-minutes {settings.max_minutes} reached at step {state.step}")
                        raise _Stop
                    times.resume()
                else:
                    if not seen:
                        raise RunError(
                            f"{where}: epoch {state.epoch} gave a rank or DataLoader worker no full batch of "
                            f"{settings.batch_size}; use a smaller --batch-size, fewer --workers or fewer processes"
                        )
                    state.epoch += 1
                    state.batch_in_epoch = 0
                    if (
                        settings.val_every
                        and state.epoch % settings.val_every == 0
                        and state.step < state.planned_steps
                    ):
                        validate()
                    continue
                break
    except _Stop:
        interrupted = True
    except KeyboardInterrupt:
        save()
        log(f"interrupted at step {state.step}; checkpoint saved, run the same command to resume")
        raise
    except torch.distributed.DistError:  # another rank stopped (killed or failed): keep what rank 0 has
        save()
        log(f"a rank stopped at step {state.step}; checkpoint saved, run the same command to resume")
        raise
    finally:
        bar.close()
    run.sync_buffers(model)  # every rank ends with rank 0's model, BatchNorm statistics included
    trace.final(state.step, model)
    save()
    if interrupted and (stop_after_steps is not None and state.step < state.planned_steps):
        run.barrier()  # the checkpoint is written before any rank returns (a caller may resume at once)
        return {"step": state.step, "stopped": True}
    validate()
    save()
    run.barrier()
    if run.is_main and log_path.exists():  # no row yet when log_every exceeds the steps and no validation
        chance = getattr(net, "chance_levels", None)
        plot_learning_curve(log_path, out / "learning_curve.png", chance=chance)
        plot_heads(log_path, out / "heads.png", chance=chance)
        events.image("learning_curve", out / "learning_curve.png", state.step)
    return {"step": state.step, "stopped": False}


class _Stop(Exception):
    pass


def _quiet(line: str) -> None:
    pass


def _append_log(path: Path, fields: tuple[str, ...], row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        if new:
            writer.writeheader()
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in fields})


def _truncate_log(path: Path, step: int, fields: tuple[str, ...]) -> None:
    """Drop log rows after `step` (written after the checkpoint a resume starts from); rewrites atomically."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
    with atomic_open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
