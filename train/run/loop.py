"""The generic training loop: Adam, schedule, time budget, checkpoints, exact resume, CSV log, validation.

The network comes from a registered method (train.registry: PPN today; further methods register
in train/registry.py): the loop asks it for targets, loss terms and log values and checkpoints its
state, and knows nothing else about it. The run folder (settings, run.json, checkpoints, the
models folder) is train.run.run_folder's; the final evaluation of a finished run (RUN/eval/,
RUN/predictions.png) is the caller's (train.run.workflow.train_and_evaluate), not the loop's.

`train_run` takes a train.run.jobs.TrainJob and runs one session in named steps: the start
(train.run.run_start: a new run's scan of its data, or a resumed run's checks against its
run.json), the restore of the last checkpoint (or a new run's weights), then epochs of steps, each
step followed by its log row, the --max-minutes plan and the checkpoint; validation after epochs;
and the finish (last checkpoint, final validation, pictures).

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
from train.data.batch import Batch
from train.data.streams import ShardStream, StreamOptions, make_loader
from train.evaluation.evaluate import evaluate_model
from train.evaluation.metrics import build_report
from train.evaluation.plot import plot_heads, plot_learning_curve
from train.method import Method, MethodContext, StepInfo
from train.registry import get_method
from train.run.distributed import Session, Trace, batches_on_every_rank, session, swapped_model
from train.run.jobs import TrainJob
from train.run.run_folder import (
    RunError,
    TrainSettings,
    checkpoint_path,
    load_checkpoint,
    load_method_state,
    resolve_device,
    restore_rng_state,
    save_checkpoint,
    write_run_json,
)
from train.run.run_start import RunStart, start_run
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


def method_loader_kwargs(net: Method, settings: TrainSettings, train: bool, max_objects: int) -> dict[str, Any]:
    """make_loader's arguments for a method's training (train=True) or evaluation loader.

    The run's loader_kwargs (max_objects: its run.json "max_objects") with the method's input size and
    sample hook; a method that reads images as stored (input_size None) gets no augmentation
    (OnlineAugment resizes to a square).
    """
    kwargs = settings.loader_kwargs(train, max_objects, net.sample_hook(train))
    kwargs["augment"] = kwargs["augment"] and net.input_size is not None
    return {**kwargs, "input_size": net.input_size}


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
    job: TrainJob,
    *,
    progress: bool = True,
    stop_after_steps: int | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train (or resume) the run of `job` (module docstring; train.run.jobs.TrainJob); no final evaluation.

    Args:
        job: the data, the run folder, the settings, the method, the device and the models folder.
        progress: show a progress bar.
        stop_after_steps: stop (with a checkpoint) after this many steps in total, as if interrupted.
        log: where progress lines go.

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
    with session(job.device) as run, RunEvents(job.out, enabled=run.is_main) as events:  # closed on every exit
        spec = get_method(job.method)
        device = resolve_device(run.device(job.device))
        if not run.is_main:  # one voice: rank 0 logs and shows progress
            log, progress = _quiet, False
        torch.manual_seed(job.settings.seed)
        start = start_run(job, spec, run.world_size)
        if run.distributed and start.data.online is None:  # online images are dealt one by one: any number of ranks
            _check_shards_per_rank(job, start, run.world_size)
        net = spec.build(start.method_config, MethodContext(job.settings, start.objects, start.stats, device,
                                                            str(start.models_dir)))  # fmt: skip
        training = _Training(job, start, net, run, events, log)
        training.begin(device)
        return training.train(progress, stop_after_steps)


def _check_shards_per_rank(job: TrainJob, start: RunStart, world_size: int) -> None:
    """RunError when a distributed run has fewer training shards than ranks (each rank reads whole shards)."""
    stream = ShardStream(job.data, split=start.data.train_split, shuffle_shards=False,
                         options=StreamOptions(rank=0, world_size=1))  # fmt: skip
    if len(stream.shards) < world_size:
        raise RunError(
            f"--data {job.data}: {len(stream.shards)} training shard(s) for {world_size} ranks; every rank reads "
            "whole shards, so render with a smaller shard_size or use fewer processes"
        )


class _Stop(Exception):
    """The run stops before its plan (stop_after_steps, or the --max-minutes budget spent)."""


class _Training:
    """One session of a run's training (train_run): the method, its optimiser, loaders and state, and
    the named steps: begin (restore or start, run.json, loaders), train (epochs of steps, validation,
    checkpoints) and finish."""

    def __init__(self, job: TrainJob, start: RunStart, net: Method, run: Session, events: RunEvents, log: Any):
        self.job, self.start, self.net, self.run, self.events, self.log = job, start, net, run, events, log
        self.settings = job.settings
        self.out = Path(job.out)
        self.meta = start.meta
        self.model = net.model
        self.optimiser = _optimiser(net, self.model, self.settings)
        self.state = _State()
        self.steps_per_epoch = start.train_samples // (self.settings.batch_size * run.world_size)
        self.fields = log_fields(net)
        self.log_path = self.out / "log.csv"
        self.last_path = checkpoint_path(self.out, "last")
        self.window: list[dict[str, float]] = []
        self.times = StepTimes()
        budget = self.settings.max_minutes
        self.budget_s = None if budget is None else 60.0 * budget
        self.planned_fixed = "planned_fixed_by_time" in self.meta
        self.timing_from: tuple[int, float] | None = None
        self.replans = 1  # the plan after REPLAN_AT of the budget

    # ------------------------------------------------------------------ begin

    def begin(self, device: torch.device) -> None:
        """Restore the checkpoint (or start a new run), write run.json, build the DDP wrapper and the loaders."""
        if self.last_path.exists():
            self._restore(device)
        else:
            self._start_new()
        run = self.run
        run.barrier()  # every rank has read the run folder before rank 0 writes to it
        self.events.resume(self.state.step)  # TensorBoard drops an earlier session's events after the checkpoint
        self.meta["threads"] = torch.get_num_threads()
        self.meta.pop("step_timing", None)  # a resumed run's is this session's
        if run.is_main:
            write_run_json(self.out, self.meta)
            _truncate_log(self.log_path, self.state.step, self.fields)
        self.ddp = run.wrap(self.model, device)  # None alone; the training step runs through it
        self.trace = Trace(run)
        self._make_loaders()
        self.clock = time.monotonic() - self.state.elapsed_s
        # samples_per_s: validation time left out
        self.window_clock = {"since": time.monotonic(), "step": self.state.step}

    def _restore(self, device: torch.device) -> None:
        """Resume from RUN/checkpoints/last.pt: model, RNGs, optimiser, state and log window."""
        net, path, state = self.net, self.last_path, None
        ckpt = load_checkpoint(path, device)
        load_method_state(net, ckpt["model"], path)  # a mismatch lists the keys and shapes
        if "rng" in ckpt:  # the global RNGs where the stopped run left them (crop jitter draws from torch's)
            restore_rng_state(ckpt["rng"])
        _load_optimiser(self.optimiser, ckpt["optimiser"], path)
        state = self.state = _State(**ckpt["state"])
        if "planned_fixed_by_time" not in self.meta:  # --epochs may change on resume
            state.planned_steps = self.settings.epochs * self.steps_per_epoch
        workers = self.start.stored_workers
        if self.start.data.online is not None and state.batch_in_epoch and workers != self.settings.num_workers:
            # The online stream skips by index arithmetic over the workers that made the batches.
            raise RunError(
                f"{self.out / 'run.json'}: this online run stopped in the middle of epoch {state.epoch} with "
                f"--workers {workers}; resume it with --workers {workers} (the batches already trained on "
                "are skipped by worker), or give a new --out"
            )
        self.window = list(ckpt.get("log_window", []))
        self.log(f"resuming {self.out} at step {state.step} (epoch {state.epoch}, batch {state.batch_in_epoch})")

    def _start_new(self) -> None:
        """A new run: --weights, the method's own start (e2e's source runs), the planned steps."""
        if self.settings.weights:
            self.log(self.net.load_weights(self.settings.weights))
        started = self.net.initialise_new_run()
        if started:
            self.log(started)
        self.state.planned_steps = self.settings.epochs * self.steps_per_epoch

    def _make_loaders(self) -> None:
        job, net, data = self.job, self.net, self.start.data
        max_objects = int(self.meta["max_objects"])
        kwargs = method_loader_kwargs(net, self.settings, True, max_objects)
        self.loader = make_loader(job.data, split=data.train_split, **kwargs)
        self.val_loader = None
        if job.val and net.detects:  # a refiner (MARN) has no detections to validate: it is evaluated at the end
            kwargs = method_loader_kwargs(net, self.settings, False, max_objects)
            self.val_loader = make_loader(job.val, split=data.val_split, **kwargs)

    # ------------------------------------------------------------------ train

    def train(self, progress: bool, stop_after_steps: int | None) -> dict[str, Any]:
        """Train to the planned step (or until stopped), then finish; train_run's result."""
        self.stop_after_steps = stop_after_steps
        self.model.train()
        self.bar = tqdm(total=self.state.planned_steps, initial=self.state.step, desc=f"train {self.net.label}",
                        unit="step", disable=not progress, dynamic_ncols=True)  # fmt: skip
        interrupted = False
        try:
            with sigterm_as_interrupt():
                while self.state.step < self.state.planned_steps and self._train_epoch():
                    pass
        except _Stop:
            interrupted = True
        except KeyboardInterrupt:
            self.save()
            self.log(f"interrupted at step {self.state.step}; checkpoint saved, run the same command to resume")
            raise
        except torch.distributed.DistError:  # another rank stopped (killed or failed): keep what rank 0 has
            self.save()
            self.log(f"a rank stopped at step {self.state.step}; checkpoint saved, run the same command to resume")
            raise
        finally:
            self.bar.close()
        return self._finish(interrupted)

    def _train_epoch(self) -> bool:
        """The current epoch's batches (after a resume, the rest of them); False when the plan ended inside it."""
        state, settings, loader = self.state, self.settings, self.loader
        loader.dataset.set_epoch(state.epoch)
        # ShardStream: read and discard the batches already trained on; OnlineStream skips
        # them by index arithmetic, without rendering them (seen counts them either way).
        skip = loader.dataset.skip_batches(state.batch_in_epoch, settings.batch_size, loader.num_workers)
        seen = state.batch_in_epoch - skip
        self.times.resume()
        for batch in batches_on_every_rank(loader, self.run):
            arrived = time.perf_counter()
            seen += 1
            if skip:
                skip -= 1
                self.times.resume()
                continue
            if state.step >= state.planned_steps:
                return False
            self._step(batch, arrived)
            self.times.resume()
        if not seen:
            raise RunError(
                f"{self.start.data.where}: epoch {state.epoch} gave a rank or DataLoader worker no full batch of "
                f"{settings.batch_size}; use a smaller --batch-size, fewer --workers or fewer processes"
            )
        state.epoch += 1
        state.batch_in_epoch = 0
        if settings.val_every and state.epoch % settings.val_every == 0 and state.step < state.planned_steps:
            self.validate()
        return True

    def _step(self, batch: Batch, arrived: float) -> None:
        """One optimiser step on a batch, then its log row, the --max-minutes plan, checkpoint and stops.

        Raises:
            _Stop: stop_after_steps reached, or the --max-minutes budget spent.
        """
        state, settings, net, optimiser = self.state, self.settings, self.net, self.optimiser
        lr = _lr_at(state.step, state.planned_steps, settings)
        for group in optimiser.param_groups:
            group["lr"] = settings.lr if group["schedule"] == "constant" else lr
        late = state.step >= settings.late_conf_fraction * state.planned_steps
        self.trace.batch(state.step, state.epoch, batch.key)
        targets = net.targets(batch)
        with swapped_model(net, self.ddp):
            terms = net.loss_terms(batch, targets, StepInfo(state.step, state.planned_steps, late, state.epoch))
        optimiser.zero_grad(set_to_none=True)
        terms["total"].backward()
        optimiser.step()
        self.times.step_done(arrived)
        state.step += 1
        state.batch_in_epoch += 1
        self.bar.update(1)
        self.window.append({k: float(v.detach()) for k, v in terms.items()})
        if state.step % settings.log_every == 0:
            self._log_window(lr, late)
        if self.budget_s is not None and not self.planned_fixed:
            self._plan_steps()
        if state.step % settings.checkpoint_every == 0:
            self.save()
        if self.stop_after_steps is not None and state.step >= self.stop_after_steps:
            raise _Stop
        if self.budget_s is not None and self.run.any_rank(time.monotonic() - self.clock > self.budget_s):
            self.log(f"--max-minutes {settings.max_minutes} reached at step {state.step}")
            raise _Stop

    def _log_window(self, lr: float, late: bool) -> None:
        """The log window's mean terms as a RUN/log.csv row, a TensorBoard row and the bar's postfix."""
        state, run, window = self.state, self.run, self.window
        mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
        window.clear()
        values = self.net.log_values(mean)
        if run.is_main:  # rank 0's losses (its own batches; DDP averages the gradients only)
            images_per_step = self.settings.batch_size * run.world_size
            _append_log(self.log_path, self.fields, {
                "kind": "train", "step": state.step, "epoch": state.epoch,
                "elapsed_s": round(time.monotonic() - self.clock, 1), "images": state.step * images_per_step,
                "loss": mean["total"], **values, "lr": lr, "late": int(late),
            })  # fmt: skip
            now = time.monotonic()
            images = (state.step - self.window_clock["step"]) * images_per_step
            per_s = images / max(now - self.window_clock["since"], 1e-9)
            self.events.train_row(state.step, {"loss": mean["total"], **values}, lr, per_s)
            self.window_clock.update(since=now, step=state.step)
        self.bar.set_postfix(loss=f"{mean['total']:.3f}", **{k: f"{v:.4g}" for k, v in values.items()})

    def _plan_steps(self) -> None:
        """--max-minutes: plan the steps from the measured step time (twice), and record the plan in run.json.

        Plan the steps from the step time measured after a warm-up (steps 5 to 25, keeping 15% of the
        budget for the validations), then once more when a fifth of the budget is spent and 20 steps
        after the first plan, from the mean step time since step 5 with the validations in it: the
        first steps run slower than the steady state, and a plan from them alone left a quarter of a
        15-minute budget unused.
        """
        state, settings, budget_s = self.state, self.settings, self.budget_s
        elapsed = time.monotonic() - self.clock
        if state.step == 5:
            self.timing_from = (state.step, time.monotonic())
            return
        timing_from = self.timing_from
        if timing_from is None or not (
            state.step == timing_from[0] + 20
            or (self.replans and elapsed > REPLAN_AT * budget_s and state.step >= timing_from[0] + 40)
        ):
            return
        first = state.step == timing_from[0] + 20
        per_step = (time.monotonic() - timing_from[1]) / (state.step - timing_from[0])
        planned = budget_plan(state.step, per_step, elapsed, budget_s, first)
        # Rank 0's plan on every rank: the schedule must agree.
        state.planned_steps = self.run.broadcast_int(min(settings.epochs * self.steps_per_epoch, planned))
        self.meta["planned_fixed_by_time"] = state.planned_steps
        if self.run.is_main:
            write_run_json(self.out, self.meta)
        self.replans -= 0 if first else 1
        self.planned_fixed = self.replans == 0
        self.bar.total = state.planned_steps
        self.log(f"--max-minutes {settings.max_minutes}: {per_step:.2f} s/step -> {state.planned_steps} steps")

    # ------------------------------------------------------------------ checkpoints, validation, the end

    def save(self, path: Path | None = None) -> None:
        """The checkpoint (default RUN/checkpoints/last.pt) and run.json's step timing; rank 0 writes."""
        path = self.last_path if path is None else path
        self.state.elapsed_s = time.monotonic() - self.clock
        if not self.run.is_main:
            return
        timing = self.times.summary()
        if timing is not None:
            self.meta["step_timing"] = timing
            write_run_json(self.out, self.meta)
        self.trace.saved(self.state.step, path)
        save_checkpoint(
            path,
            {
                "model": self.net.state_dict(),
                "optimiser": self.optimiser.state_dict(),
                "state": dataclasses.asdict(self.state),
                "log_window": list(self.window),
            },  # the log window too, so a resumed run logs exactly what an uninterrupted one does
        )

    def validate(self) -> None:
        """Rank 0 scores the model on the validation loader: a log row, TensorBoard, best.pt on a new best AUC."""
        if self.val_loader is None:
            return
        run, state = self.run, self.state
        if not run.is_main:
            run.barrier()  # rank 0 validates
            return
        validation_from = time.monotonic()
        self.model.eval()
        max_images = self.settings.max_val_images
        records, _ = evaluate_model(self.net, self.val_loader, self.start.objects, self.start.stats,
                                    max_images=max_images, progress=False, baseline=False)  # fmt: skip
        self.model.train()
        row = build_report(records)["overall"]["class_mean"]
        _append_log(self.log_path, self.fields, {
            "kind": "val", "step": state.step, "epoch": state.epoch,
            "elapsed_s": round(time.monotonic() - self.clock, 1), "images": "", **{k: row.get(k) for k in VAL_FIELDS},
        })  # fmt: skip
        self.events.validation(state.step, {k: row.get(k) for k in VAL_FIELDS})
        self.log(
            f"val step {state.step}: ADD(-S) {row['add_s_10pct']:.1f}  AUC {row['add_s_auc']:.1f}  "
            f"2D-Proj {row['proj2d_5px']:.1f}"
        )
        if row["add_s_auc"] > state.best_auc:
            state.best_auc = row["add_s_auc"]
            self.save(checkpoint_path(self.out, "best"))
        self.window_clock["since"] += time.monotonic() - validation_from
        run.barrier()

    def _finish(self, interrupted: bool) -> dict[str, Any]:
        """The last checkpoint, the final validation and the pictures (none when stop_after_steps stopped it)."""
        run, state = self.run, self.state
        run.sync_buffers(self.model)  # every rank ends with rank 0's model, BatchNorm statistics included
        self.trace.final(state.step, self.model)
        self.save()
        if interrupted and (self.stop_after_steps is not None and state.step < state.planned_steps):
            run.barrier()  # the checkpoint is written before any rank returns (a caller may resume at once)
            return {"step": state.step, "stopped": True}
        self.validate()
        self.save()
        run.barrier()
        if run.is_main and self.log_path.exists():  # no row yet when log_every exceeds the steps and no validation
            chance = getattr(self.net, "chance_levels", None)
            plot_learning_curve(self.log_path, self.out / "learning_curve.png", chance=chance)
            plot_heads(self.log_path, self.out / "heads.png", chance=chance)
            self.events.image("learning_curve", self.out / "learning_curve.png", state.step)
        return {"step": state.step, "stopped": False}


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
