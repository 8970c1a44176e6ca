"""Train a PPN on streamed shards: Adam, checkpoints, exact resume, CSV log, validation, curve.

A run is a folder:

    RUN/run.json            settings, PPN config, classes (obj_ids), pose statistics (depth_ref, mean pose)
    RUN/checkpoints/last.pt model, optimiser, step / epoch / batch position (atomic; every N steps and on exit)
    RUN/checkpoints/best.pt the model with the best validation ADD(-S) AUC so far
    RUN/log.csv             one row per logged training window and per validation
    RUN/learning_curve.png  losses and validation metrics against the step
    RUN/predictions.png     validation images with ground-truth (red) and predicted (cyan) 3D boxes
    RUN/eval/               the final evaluation tables (JSON, CSV) of the model and of the mean-pose baseline

Resume is exact: everything the next step depends on is a function of (seed, epoch, batch
position) or is in the checkpoint, so a run stopped and resumed reaches the same weights as one
that never stopped (tested). `--max-minutes` fixes the planned number of steps from the measured
step time early on, stores it, and from then on the schedule (the lambda switch of the
confidence loss, the learning-rate decay) depends on the step only.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from synthgen.dataset.shards import write_json_atomic
from train.data import ShardStream, collate_samples
from train.decode import decode_poses
from train.evaluate import PoseStatistics, pose_statistics
from train.losses import PPNLossWeights, ppn_loss
from train.models.ppn import PPN, PPNConfig, ppn_config
from train.objects import ObjectSet, load_object_set
from train.targets import build_ppn_targets
from train.transforms import OnlineAugment, resize_to_input

__all__ = ["RunError", "TrainSettings", "load_run", "ppn_loader", "resolve_split", "train_ppn"]

LOG_FIELDS = (
    "kind", "step", "epoch", "elapsed_s", "images", "loss", "pose_mm", "conf", "lr", "late",
    "add_s_10pct", "add_s_auc", "add_auc", "proj2d_5px", "class_acc",
)  # fmt: skip


class RunError(RuntimeError):
    """A run folder that cannot be started or resumed as asked; the message says why and what to do."""


@dataclass(frozen=True)
class TrainSettings:
    """Everything a training run depends on (stored in RUN/run.json; a resume must match it).

    Attributes:
        config: PPN config name ("tiny" or "full", train.models.ppn.PPN_CONFIGS).
        epochs: passes over the training shards (planned).
        max_minutes: wall-clock budget; the planned steps are cut to fit it (module docstring).
        batch_size, lr, weight_decay: Adam's.
        lr_final_fraction: the learning rate decays (cosine) to lr * this at the last planned step.
        late_conf_fraction: after this fraction of the planned steps, lambda = 1 on every cell.
        seed: initialisation, shard order, shuffle buffer and augmentation.
        num_workers: DataLoader workers. shuffle_buffer: samples per worker.
        checkpoint_every: steps between checkpoints. log_every: steps per log row.
        val_every: epochs between validations (0: only at the end). max_val_images: cap per validation.
        loss_points: model points per class in L_pose (a fixed random subset of the M sampled).
        eval_points: model points per class for the metrics (M = 10,000 in the method).
        conf_threshold: detection threshold at evaluation.
        augment: online augmentation (train.transforms.OnlineAugment) on training images.
        pose_loss: "disentangled" (default) or "coupled" (the method's Eq. 3.8), see train.losses.
        weights: optional local weight file (.weights: Darknet encoder; .pt: a PPN state dict).
    """

    config: str = "tiny"
    epochs: int = 20
    max_minutes: float | None = None
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.0
    lr_final_fraction: float = 0.05
    late_conf_fraction: float = 0.5
    seed: int = 0
    num_workers: int = 1
    shuffle_buffer: int = 128
    checkpoint_every: int = 200
    log_every: int = 10
    val_every: int = 1
    max_val_images: int | None = 200
    loss_points: int = 500
    eval_points: int = 10_000
    conf_threshold: float = 0.1
    augment: bool = True
    pose_loss: str = "disentangled"
    weights: str | None = None

    # Settings that may change between a run and its resume without changing its result so far.
    RESUMABLE_CHANGES = ("epochs", "max_minutes", "num_workers", "checkpoint_every", "val_every", "max_val_images")


def resolve_split(source: str, preferred: str) -> str | None:
    """`preferred` when `source` is a dataset folder that has that split, else None (all shards)."""
    path = Path(source)
    if not path.is_dir():
        return None
    from synthgen.dataset.manifest import dataset_shards

    splits = {e.split for e in dataset_shards(path)}
    return preferred if preferred in splits else None


def _device(name: str | torch.device) -> torch.device:
    name = str(name)
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RunError(f"--device {name}: CUDA is not available on this machine (torch {torch.__version__}); use cpu")
    return torch.device(name)


def _scan_instances(source: str, split: str | None) -> tuple[list[tuple[int, np.ndarray, np.ndarray]], int, int]:
    """(obj_id, R, t) of every training instance, the sample count and the most instances in one sample.

    Local shards are read without decoding images (gt.json only).
    """
    from synthgen.dataset import bop_io
    from synthgen.dataset.shards import iter_shard

    instances: list[tuple[int, np.ndarray, np.ndarray]] = []
    samples = most = 0
    stream = ShardStream(source, split=split, shuffle_shards=False)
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
            one = ShardStream([shard], shuffle_shards=False, max_objects=64)
            for sample in one:
                real = np.flatnonzero(sample["valid"].numpy())
                for i in real:
                    R, t = sample["R"][i].double().numpy(), sample["t"][i].double().numpy()
                    instances.append((int(sample["obj_ids"][i]), R, t))
                samples, most = samples + 1, max(most, len(real))
    return instances, samples, most


def _input_focal(source: str, split: str | None, size: int) -> float:
    """sqrt(f_x f_y) of the first training sample's K after the resize to the network input (pixels)."""
    stream = ShardStream(source, split=split, shuffle_shards=False, transform=lambda d, rng: resize_to_input(d, size))
    K = next(iter(stream))["K"]
    return float((K[0, 0] * K[1, 1]).sqrt())


def ppn_loader(
    source: str, split: str | None, size: int, settings: TrainSettings, train: bool, max_objects: int
) -> torch.utils.data.DataLoader:
    """The DataLoader a run reads: resized to `size` (K updated), augmented online when training.

    Training loaders shuffle shards and samples (seeded by settings.seed and the epoch) and drop
    the last incomplete batch; evaluation loaders read in file order.
    """
    augment = OnlineAugment(size) if (train and settings.augment) else None

    def transform(decoded: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        return augment(decoded, rng) if augment is not None else resize_to_input(decoded, size)

    dataset = ShardStream(
        source,
        split=split,
        shuffle_shards=train,
        shuffle_buffer=settings.shuffle_buffer if train else 0,
        seed=settings.seed,
        max_objects=max_objects,
        transform=transform,
    )
    workers = settings.num_workers
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=settings.batch_size,
        num_workers=workers,
        collate_fn=collate_samples,
        persistent_workers=workers > 0,
        prefetch_factor=4 if workers > 0 else None,
        drop_last=train,
    )


def _lr_at(step: int, planned: int, settings: TrainSettings) -> float:
    progress = min(1.0, step / max(planned, 1))
    floor = settings.lr_final_fraction
    return settings.lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))


def _save_atomic(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


@dataclass
class _State:
    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    planned_steps: int = 0
    elapsed_s: float = 0.0
    best_auc: float = -1.0


def load_run(run_dir: str | Path, device: str = "cpu", checkpoint: str = "best") -> tuple[PPN, dict[str, Any]]:
    """The model of a run folder (best or last checkpoint) and its run.json.

    Raises:
        RunError: no run.json or no such checkpoint, naming the path.
    """
    run = Path(run_dir)
    meta_path = run / "run.json"
    if not meta_path.exists():
        raise RunError(f"{meta_path}: missing; is {run} a folder written by `python -m train ppn`?")
    meta = json.loads(meta_path.read_text())
    path = run / "checkpoints" / f"{checkpoint}.pt"
    if not path.exists() and checkpoint == "best":
        path = run / "checkpoints" / "last.pt"
    if not path.exists():
        raise RunError(f"{path}: missing; the run has not saved a checkpoint yet")
    model = PPN(PPNConfig(**meta["ppn_config"]))
    state = torch.load(path, map_location="cpu", weights_only=False)
    model.load_state_dict(state["model"])
    return model.to(_device(device)).eval(), meta


def _class_tensors(objects: ObjectSet, n: int, seed: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    pts = []
    for c in objects.classes:
        idx = rng.choice(len(c.points), size=min(n, len(c.points)), replace=False)
        pts.append(torch.from_numpy(c.points[idx]))
    return torch.stack(pts).to(device), torch.tensor([c.symmetric for c in objects.classes], device=device)


def train_ppn(
    data: str,
    val: str | None,
    out: str | Path,
    settings: TrainSettings = TrainSettings(),
    device: str = "cpu",
    models: str | None = None,
    progress: bool = True,
    stop_after_steps: int | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train (or resume) a PPN run in `out` (module docstring); returns the final report dict.

    Args:
        data: training shards: a dataset folder (its "train" split when it has one) or URLs.
        val: validation shards: a dataset folder (its "val" split when it has one) or URLs; None: no validation.
        out: the run folder; an existing run with the same settings resumes.
        settings: TrainSettings. device: "cpu" or "cuda[:i]".
        models: BOP models folder (default: DATA/models for a dataset folder).
        stop_after_steps: stop (with a checkpoint) after this many steps in total, as if interrupted.
        log: where progress lines go.

    Raises:
        RunError: a run folder with other settings, no models, no CUDA; the message says what to do.
    """
    from train.evaluate import evaluate_model, evaluate_run

    out = Path(out)
    dev = _device(device)
    torch.manual_seed(settings.seed)
    train_split = resolve_split(data, "train")
    val_split = resolve_split(val, "val") if val else None
    models_dir = models or (data if Path(data).is_dir() else None)
    if models_dir is None:
        raise RunError(f"--data {data}: not a local dataset folder, so give --models DIR (a BOP models folder)")
    meta_path = out / "run.json"
    last_path = out / "checkpoints" / "last.pt"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        old = meta["settings"]
        diff = [
            f"{k}: {old.get(k)!r} -> {v!r}"
            for k, v in dataclasses.asdict(settings).items()
            if k not in TrainSettings.RESUMABLE_CHANGES and old.get(k) != v
        ]
        if diff:
            raise RunError(
                f"{meta_path}: this run was started with other settings ({'; '.join(diff)}); "
                "resume with the same settings or give a new --out"
            )
        objects = load_object_set(models_dir, meta["obj_ids"], settings.eval_points, settings.seed)
        stats = PoseStatistics.from_json(meta["pose_statistics"])
        cfg = PPNConfig(**meta["ppn_config"])
        n_train = int(meta["train_samples"])
        meta["settings"] = dataclasses.asdict(settings)
    else:
        instances, n_train, most = _scan_instances(data, train_split)
        if n_train < settings.batch_size:
            raise RunError(f"--data {data}: {n_train} training samples, fewer than one batch of {settings.batch_size}")
        stats = pose_statistics(instances, _input_focal(data, train_split, ppn_config(settings.config, 1).input_size))
        objects = load_object_set(models_dir, sorted(stats.counts), settings.eval_points, settings.seed)
        cfg = ppn_config(settings.config, len(objects))
        meta = {
            "settings": dataclasses.asdict(settings),
            "ppn_config": dataclasses.asdict(cfg),
            "obj_ids": objects.obj_ids,
            "class_names": objects.names,
            "pose_statistics": stats.to_json(),
            "train_samples": n_train,
            "max_objects": max(8, most),
            "data": str(data),
            "val": None if val is None else str(val),
            "torch": torch.__version__,
        }
        out.mkdir(parents=True, exist_ok=True)
    max_objects = int(meta["max_objects"])
    model = PPN(cfg).to(dev)
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    state = _State()
    steps_per_epoch = n_train // settings.batch_size
    ckpt: dict[str, Any] = {}
    if last_path.exists():
        ckpt = torch.load(last_path, map_location=dev, weights_only=False)
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimiser"])
        state = _State(**ckpt["state"])
        if "planned_fixed_by_time" not in meta:  # --epochs may change on resume
            state.planned_steps = settings.epochs * steps_per_epoch
        log(f"resuming {out} at step {state.step} (epoch {state.epoch}, batch {state.batch_in_epoch})")
    else:
        if settings.weights:
            log(model.load_weights(settings.weights))
        state.planned_steps = settings.epochs * steps_per_epoch
    write_json_atomic(meta_path, meta)
    _truncate_log(out / "log.csv", state.step)
    table = torch.from_numpy(objects.lookup_table())
    points, symmetric = _class_tensors(objects, settings.loss_points, settings.seed, dev)
    weights = PPNLossWeights()
    loader = ppn_loader(data, train_split, cfg.input_size, settings, train=True, max_objects=max_objects)
    val_settings = dataclasses.replace(settings, num_workers=min(1, settings.num_workers))
    val_loader = ppn_loader(val, val_split, cfg.input_size, val_settings, False, max_objects) if val else None
    budget_s = None if settings.max_minutes is None else 60.0 * settings.max_minutes
    planned_fixed = "planned_fixed_by_time" in meta
    start = time.monotonic() - state.elapsed_s
    window: list[dict[str, float]] = list(ckpt.get("log_window", []))
    interrupted = False

    def save(path: Path = last_path) -> None:
        state.elapsed_s = time.monotonic() - start
        _save_atomic(
            {
                "model": model.state_dict(),
                "optimiser": optimiser.state_dict(),
                "state": dataclasses.asdict(state),
                "log_window": list(window),
            },
            path,  # the log window too, so a resumed run logs exactly what an uninterrupted one does
        )

    def validate() -> None:
        if val_loader is None:
            return
        model.eval()
        records, _ = evaluate_model(
            model, val_loader, objects, stats, cfg, dev, settings.conf_threshold,
            max_images=settings.max_val_images, progress=False, baseline=False,
        )  # fmt: skip
        model.train()
        from train.metrics import build_report

        row = build_report(records)["overall"]["class_mean"]
        _append_log(out / "log.csv", {
            "kind": "val", "step": state.step, "epoch": state.epoch, "elapsed_s": round(time.monotonic() - start, 1),
            "images": "", **{k: row.get(k) for k in ("add_s_10pct", "add_s_auc", "add_auc", "proj2d_5px", "class_acc")},
        })  # fmt: skip
        log(
            f"val step {state.step}: ADD(-S) {row['add_s_10pct']:.1f}  AUC {row['add_s_auc']:.1f}  "
            f"2D-Proj {row['proj2d_5px']:.1f}"
        )
        if row["add_s_auc"] > state.best_auc:
            state.best_auc = row["add_s_auc"]
            save(out / "checkpoints" / "best.pt")

    model.train()
    bar = tqdm(total=state.planned_steps, initial=state.step, desc=f"train {cfg.name} PPN", unit="step",
               disable=not progress, dynamic_ncols=True)  # fmt: skip
    timing_from: tuple[int, float] | None = None
    try:
        while state.step < state.planned_steps:
            loader.dataset.set_epoch(state.epoch)
            skip = state.batch_in_epoch
            for batch in loader:
                if skip:
                    skip -= 1
                    continue
                if state.step >= state.planned_steps:
                    break
                lr = _lr_at(state.step, state.planned_steps, settings)
                for group in optimiser.param_groups:
                    group["lr"] = lr
                late = state.step >= settings.late_conf_fraction * state.planned_steps
                images = batch["image"].to(dev, non_blocking=True)
                targets = build_ppn_targets(batch, table, len(objects), cfg.input_size, cfg.grid)
                poses = decode_poses(
                    model(images), batch["K"].to(dev), cfg.input_size, stats.depth_ref, stats.focal_ref
                )
                losses = ppn_loss(poses, targets, points, symmetric, weights, late=late, mode=settings.pose_loss)
                optimiser.zero_grad(set_to_none=True)
                losses["total"].backward()
                optimiser.step()
                state.step += 1
                state.batch_in_epoch += 1
                bar.update(1)
                window.append({k: float(v.detach()) for k, v in losses.items()})
                if state.step % settings.log_every == 0:
                    mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                    window.clear()
                    _append_log(out / "log.csv", {
                        "kind": "train", "step": state.step, "epoch": state.epoch,
                        "elapsed_s": round(time.monotonic() - start, 1), "images": state.step * settings.batch_size,
                        "loss": mean["total"], "pose_mm": mean["pose"], "conf": mean["conf"], "lr": lr,
                        "late": int(late),
                    })  # fmt: skip
                    bar.set_postfix(
                        loss=f"{mean['total']:.3f}", pose_mm=f"{mean['pose']:.1f}", conf=f"{mean['conf']:.3f}"
                    )
                if budget_s is not None and not planned_fixed:
                    # Fix the planned steps from the step time measured after a warm-up.
                    if state.step == 5:
                        timing_from = (state.step, time.monotonic())
                    elif timing_from is not None and state.step == timing_from[0] + 20:
                        per_step = (time.monotonic() - timing_from[1]) / 20
                        remaining = 0.85 * budget_s - (time.monotonic() - start)  # 15% for validations
                        planned = state.step + max(1, int(remaining / per_step))
                        state.planned_steps = min(state.planned_steps, planned)
                        meta["planned_fixed_by_time"] = state.planned_steps
                        write_json_atomic(meta_path, meta)
                        planned_fixed = True
                        bar.total = state.planned_steps
                        log(
                            f"--max-minutes {settings.max_minutes}: {per_step:.2f} s/step "
                            f"-> {state.planned_steps} steps"
                        )
                if state.step % settings.checkpoint_every == 0:
                    save()
                if stop_after_steps is not None and state.step >= stop_after_steps:
                    raise _Stop
                if budget_s is not None and time.monotonic() - start > budget_s:
                    log(f"--max-minutes {settings.max_minutes} reached at step {state.step}")
                    raise _Stop
            else:
                state.epoch += 1
                state.batch_in_epoch = 0
                if settings.val_every and state.epoch % settings.val_every == 0 and state.step < state.planned_steps:
                    validate()
                continue
            break
    except _Stop:
        interrupted = True
    except KeyboardInterrupt:
        save()
        log(f"interrupted at step {state.step}; checkpoint saved, run the same command to resume")
        raise
    finally:
        bar.close()
    save()
    if interrupted and (stop_after_steps is not None and state.step < state.planned_steps):
        return {"step": state.step, "stopped": True}
    validate()
    save()
    plot_path = out / "learning_curve.png"
    from train.plot import plot_learning_curve

    plot_learning_curve(out / "log.csv", plot_path)
    report = {"step": state.step, "stopped": False}
    if val_loader is not None:
        report.update(evaluate_run(out, val, val_split, device=dev, progress=progress, log=log))
        from train.visualize import draw_predictions

        log(f"predictions drawn in {draw_predictions(out, val, out / 'predictions.png', split=val_split, device=dev)}")
    return report


class _Stop(Exception):
    pass


def _append_log(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
        if new:
            writer.writeheader()
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in LOG_FIELDS})


def _truncate_log(path: Path, step: int) -> None:
    """Drop log rows after `step` (written after the checkpoint a resume starts from)."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)
