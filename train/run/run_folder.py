"""A training run's folder: its settings, run.json, checkpoints, models folder, and loading a trained run.

A run is a folder (docs/architecture.md, "Trainer"):

    RUN/run.json            settings, method name and config, classes (obj_ids), pose statistics,
                            the training data, the BOP models folder it was built from
    RUN/checkpoints/last.pt model, optimiser, step / epoch / batch position, RNG states (atomic; every N
                            steps and on exit); tensors and plain Python values only, read with
                            torch.load(weights_only=True)
    RUN/checkpoints/best.pt the model with the best validation ADD(-S) AUC so far
    RUN/log.csv             one row per logged training window and per validation (train.run.loop)
    RUN/learning_curve.png  losses and validation metrics against the step (train.evaluation.plot)
    RUN/predictions.png     validation images with ground-truth and predicted 3D boxes (train.run.visualize)
    RUN/eval/               final evaluation tables of the model and the mean-pose baseline (train.run.evaluate_run)
    RUN/tensorboard/        TensorBoard events: log.csv's rows, samples/s, the two pictures (train.run.tensorboard_log)

run.json's keys: "settings" (TrainSettings), "method" (a train.registry name, "ppn") and
"method_config" (that method's JSON config), "obj_ids", "class_names", "pose_statistics"
(train.data.pose_stats), "train_samples", "max_objects", "data", "val", "models" (the resolved BOP
models folder, absolute), "torch", "world_size" (the number of torchrun ranks it trains on; a
resume needs the same; absent in older runs: 1). A run.json of the older layout ("ppn_config" instead of
"method" / "method_config", no "models") reads as method "ppn" with that config.

This module is the one place that reads and writes these files and finds a run's models
folder; the loop (train.run.loop), the evaluation (train.evaluation.evaluate) and the pictures
(train.run.visualize) import it, never each other's run handling.
"""

from __future__ import annotations

import dataclasses
import json
import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from synthgen.core.files import atomic_open, write_json_atomic
from train.backbones.weights import WeightFileError, load_checked_state, read_torch_file
from train.data.objects import ObjectSet, load_object_set
from train.data.pose_stats import PoseStatistics
from train.data.streams import SampleHook, StreamOptions
from train.method import Method, MethodContext
from train.registry import get_method

__all__ = [
    "RUN_JSON",
    "LoadedRun",
    "RunError",
    "TrainSettings",
    "checkpoint_path",
    "load_checkpoint",
    "load_method_state",
    "load_run",
    "models_folder",
    "read_run_json",
    "resolve_device",
    "resolve_split",
    "restore_rng_state",
    "rng_state",
    "save_checkpoint",
    "write_run_json",
]

RUN_JSON = "run.json"


class RunError(RuntimeError):
    """A run folder that cannot be started, resumed or read as asked; the message says why and what to do."""


@dataclass(frozen=True)
class TrainSettings:
    """Everything a training run depends on (stored in RUN/run.json; a resume must match it).

    Attributes:
        config: the method's named size (PPN: "tiny" or "full", train.ppn.network.PPN_CONFIGS).
        epochs: passes over the training shards (planned).
        max_minutes: wall-clock budget; the planned steps are cut to fit it (train.run.loop).
        batch_size: images per step and rank (under torchrun N ranks train on N * batch_size a step).
        lr, weight_decay: Adam's.
        lr_final_fraction: the learning rate decays (cosine) to lr * this at the last planned step.
        lr_warmup_steps: the learning rate rises linearly to lr over the first this many steps, at
            most a tenth of the planned steps (0: no warm-up; a run.json without the key had none).
        late_conf_fraction: the schedule's late phase starts after this fraction of the planned
            steps (PPN: lambda = 1 on every cell from then on).
        seed: initialisation, shard order, shuffle buffer and augmentation.
        num_workers: DataLoader workers. shuffle_buffer: samples per worker.
        checkpoint_every: steps between checkpoints. log_every: steps per log row.
        val_every: epochs between validations (0: only at the end). max_val_images: cap per validation.
        loss_points: model points per class in PPN's L_pose (a fixed random subset of the M sampled).
        eval_points: model points per class for the metrics (M = 10,000 in the method).
        conf_threshold: detection threshold at evaluation.
        augment: online augmentation (train.data.transforms.OnlineAugment) on training images.
        pose_loss: PPN's L_pose, "disentangled" (default) or "coupled" (the method's Eq. 3.8), train.ppn.losses.
        weights: optional local weight file (PPN: .weights Darknet encoder, .pt a PPN state dict).
        method_options: a new run's method options (`python -m train ppn --rotation 6d ...`: the keys of
            train.ppn.method.OPTION_KEYS, train.marn.method.OPTION_KEYS or e2e's), which the method's
            new_config turns into run.json's "method_config"; a resumed run uses its stored
            method_config (train.__main__ refuses other options).
        on_error: how the run's shard streams treat a bad sample or shard, "raise" or "skip"
            (train.data.streams.ShardStream; `--on-error`).

    method_options and on_error are not stored in run.json's "settings" (`to_json`) and a resume
    may change them: the options live in "method_config", and on_error is how this session reads.
    """

    config: str = "tiny"
    epochs: int = 20
    max_minutes: float | None = None
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.0
    lr_final_fraction: float = 0.05
    lr_warmup_steps: int = 0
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
    method_options: Mapping[str, Any] = field(default_factory=dict, hash=False)
    on_error: str = "raise"

    # Settings that may change between a run and its resume without changing its result so far.
    RESUMABLE_CHANGES = ("epochs", "max_minutes", "num_workers", "checkpoint_every", "val_every", "max_val_images")
    # Fields that run.json's "settings" leaves out (class docstring).
    NOT_STORED = ("method_options", "on_error")

    @classmethod
    def from_json(cls, data: Mapping[str, Any], where: str = RUN_JSON) -> TrainSettings:
        """The settings stored in a run.json ("settings").

        Raises:
            RunError: a field this trainer does not know, naming the file and the fields.
        """
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise RunError(
                f"{where}: settings {unknown} are unknown to this trainer; was the run written by a newer version?"
            )
        return cls(**data)

    def to_json(self) -> dict[str, Any]:
        """run.json's "settings": every field but NOT_STORED, in field order."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in self.NOT_STORED}

    def changes_from(self, old: Mapping[str, Any]) -> list[str]:
        """One "field: old -> new" per setting that differs from a run's stored ones and may not change on resume."""
        return [
            f"{k}: {old.get(k)!r} -> {v!r}"
            for k, v in self.to_json().items()
            if k not in self.RESUMABLE_CHANGES and old.get(k) != v
        ]

    def loader_kwargs(self, train: bool, max_objects: int, sample_hook: SampleHook | None = None) -> dict[str, Any]:
        """train.data.streams.make_loader's arguments for a run's training (train=True) or evaluation loader.

        Training loaders shuffle shards and samples (seeded by seed and the epoch), augment when
        `augment` is set and drop the last incomplete batch; evaluation loaders read in file order
        with at most one worker. max_objects: the run's instance slots (run.json "max_objects");
        sample_hook: the method's (train.method.Method.sample_hook).
        """
        return {
            "batch_size": self.batch_size,
            "num_workers": self.num_workers if train else min(1, self.num_workers),
            "shuffle_shards": train,
            "shuffle_buffer": self.shuffle_buffer if train else 0,
            "on_error": self.on_error,
            "options": StreamOptions(seed=self.seed, max_objects=max_objects, sample_hook=sample_hook),
            "drop_last": train,
            "augment": train and self.augment,
        }


def resolve_device(name: str | torch.device) -> torch.device:
    """A torch device from "cpu", "cuda" or "cuda:i".

    Raises:
        RunError: CUDA asked for but not available.
    """
    name = str(name)
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RunError(f"--device {name}: CUDA is not available on this machine (torch {torch.__version__}); use cpu")
    return torch.device(name)


def resolve_split(source: str | Path | None, preferred: str) -> str | None:
    """`preferred` when `source` is a dataset folder that has that split, else None (all shards)."""
    if source is None:
        return None
    path = Path(source)
    if not path.is_dir():
        return None
    from synthgen.dataset.manifest import dataset_shards

    splits = {e.split for e in dataset_shards(path)}
    return preferred if preferred in splits else None


# ----------------------------------------------------------------------------- run.json


def read_run_json(run_dir: str | Path) -> dict[str, Any]:
    """RUN/run.json, in the current layout (module docstring; an older one is converted on read).

    Raises:
        RunError: no run.json, one that is not a JSON object, or one that names no method; the
            message says what to do.
    """
    path = Path(run_dir) / RUN_JSON
    if not path.exists():
        raise RunError(f"{path}: missing; is {Path(run_dir)} a folder written by `python -m train ppn`?")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunError(
            f"{path}: not valid JSON ({exc}); the run folder is damaged: restore run.json or give a new --out"
        ) from None
    if not isinstance(meta, dict):
        raise RunError(
            f"{path}: expected a JSON object, got {type(meta).__name__}; not a run.json written by `python -m train`"
        )
    if "method" not in meta:
        if "ppn_config" not in meta:
            raise RunError(f"{path}: neither 'method' nor 'ppn_config'; not a run.json written by `python -m train`")
        meta["method"] = "ppn"
        meta["method_config"] = meta.pop("ppn_config")
    if "method_config" not in meta:
        raise RunError(f"{path}: 'method' {meta['method']!r} without 'method_config'; the file is damaged")
    return meta


def write_run_json(run_dir: str | Path, meta: Mapping[str, Any]) -> None:
    """Write RUN/run.json atomically (synthgen.core.files.write_json_atomic)."""
    write_json_atomic(Path(run_dir) / RUN_JSON, dict(meta))


# ----------------------------------------------------------------------------- checkpoints


def checkpoint_path(run_dir: str | Path, which: str = "last") -> Path:
    """RUN/checkpoints/WHICH.pt ("last" or "best"; the file need not exist)."""
    if which not in ("last", "best"):
        raise ValueError(f"checkpoint must be 'last' or 'best', got {which!r}")
    return Path(run_dir) / "checkpoints" / f"{which}.pt"


def save_checkpoint(path: str | Path, payload: Mapping[str, Any]) -> None:
    """torch.save `payload` to `path` atomically (synthgen.core.files.atomic_open); creates the folder.

    The payload should hold tensors and plain Python values only (dicts, lists, tuples, str, int,
    float, bool, None), so that load_checkpoint reads it with weights_only=True. Unless it has an
    "rng" entry, the process's RNG states are added under "rng" (rng_state()).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(payload)
    payload.setdefault("rng", rng_state())
    with atomic_open(path, "wb") as fh:
        torch.save(payload, fh)


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """A checkpoint written by `save_checkpoint`, tensors mapped to `device` (torch.load, weights_only=True).

    Keys: "model" (the method's state_dict), "optimiser", "state" (step, epoch, batch_in_epoch,
    planned_steps, elapsed_s, best_auc), "log_window" (train.run.loop) and "rng" (rng_state(); absent
    in checkpoints written before it was stored).

    Raises:
        FileNotFoundError: no such file.
        WeightFileError (a ValueError): the file is truncated or not a PyTorch file, holds pickled
            Python objects (a checkpoint of an older trainer), or is no dict with a "model" entry;
            the message names the file and what to do.
    """
    path = Path(path)
    ckpt = read_torch_file(
        path,
        kind="checkpoint",
        fix="it was cut short or damaged (checkpoints are written atomically: by a copy, or a full disk); copy "
        "it again, evaluate the run's other checkpoint (--checkpoint best / last), or delete it to train the "
        "run again from its start",
        refused_fix="it was written by an older trainer, which pickled them. Start the run again with a new "
        "--out; or, if you trust the file, keep its weights for --weights: "
        f"torch.save(torch.load({str(path)!r}, weights_only=False)['model'], 'model.pt')",
        map_location=device,
    )
    if not isinstance(ckpt, Mapping) or "model" not in ckpt:
        keys = sorted(map(str, ckpt)) if isinstance(ckpt, Mapping) else type(ckpt).__name__
        raise WeightFileError(
            f"{path}: not a checkpoint written by `python -m train` (expected a dict with 'model', got {keys})"
        )
    return dict(ckpt)


def load_method_state(method: Method, state: Mapping[str, Any], path: str | Path) -> None:
    """Restore a checkpoint's "model" (read from `path`) into `method`, after checking every key and shape.

    Raises:
        WeightFileError (a ValueError): the keys or shapes differ from the method's (at most 5 of the
            missing, unexpected and wrong-shape keys listed, the rest counted); nothing is loaded.
    """
    load_checked_state(
        method,
        state,
        path,
        label=method.label,
        fix="The checkpoint was written by a run of another method, --config or class list; was it copied "
        "from another run folder? Use that run's own folder, or start a new --out",
    )


def rng_state() -> dict[str, Any]:
    """The process's global RNG states (torch, CUDA when initialised, numpy's legacy one, Python's) as
    tensors and plain Python values, which torch.load(weights_only=True) reads back; see restore_rng_state.
    """
    name, keys, pos, has_gauss, cached_gaussian = np.random.get_state(legacy=True)
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "bit_generator": str(name),
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached_gaussian),
        },
        "python": random.getstate(),  # (version, tuple of 625 ints, None): plain types
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Set the process's global RNG states to `state` (rng_state(), maybe read back from a checkpoint).

    The CUDA states are restored when this process has as many GPUs as were saved; a checkpoint
    loaded onto a GPU (map_location) is fine, the states are copied back to the CPU.
    """
    torch.set_rng_state(state["torch"].cpu())
    legacy = state["numpy"]
    keys = legacy["keys"].cpu().numpy().astype(np.uint32)
    np.random.set_state((legacy["bit_generator"], keys, legacy["pos"], legacy["has_gauss"], legacy["cached_gaussian"]))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available() and torch.cuda.device_count() == len(cuda):
        torch.cuda.set_rng_state_all([s.cpu() for s in cuda])


# ----------------------------------------------------------------------------- models folder


def _bop_models(folder: Path) -> Path | None:
    """FOLDER/models or FOLDER itself, whichever holds models_info.json (in that order)."""
    for candidate in (folder / "models", folder):
        if (candidate / "models_info.json").is_file():
            return candidate
    return None


def models_folder(
    models: str | Path | None = None, data: str | Path | None = None, meta: Mapping[str, Any] | None = None
) -> Path:
    """The BOP models folder (models_info.json + obj_XXXXXX.ply) a run's classes are read from.

    The first that applies: `models` given (--models: a BOP models folder or a dataset folder
    holding models/); `data` when it is a local dataset folder with models/; the folder recorded
    in the run's run.json ("models"); the run's training data folder (runs written before
    "models" was recorded).

    Args:
        models: an explicit folder, or None.
        data: the dataset being read (folder or shard URLs), or None.
        meta: the run's run.json (read_run_json), or None for a new run.

    Returns:
        The absolute folder.

    Raises:
        RunError: `models` holds no models_info.json, or no candidate does; the message lists
            what was tried and says to give --models.
    """
    if models is not None:
        found = _bop_models(Path(models))
        if found is None:
            raise RunError(
                f"--models {models}: no models_info.json in it or in its models/ subfolder; give a BOP models "
                "folder (e.g. DATASET/models of a dataset written by `synthgen render`)"
            )
        return found.resolve()
    tried = []
    candidates = [("data", data)]
    if meta is not None:
        candidates += [(f"{RUN_JSON} 'models'", meta.get("models")), (f"{RUN_JSON} 'data'", meta.get("data"))]
    for label, value in candidates:
        if value is None:
            continue
        folder = Path(value)
        if folder.is_dir() and (found := _bop_models(folder)) is not None:
            return found.resolve()
        tried.append(f"{label} {value}")
    what = "; ".join(tried) if tried else "nothing given"
    raise RunError(f"no BOP models folder found ({what}); give --models DIR (a BOP models folder, e.g. DATASET/models)")


# ----------------------------------------------------------------------------- a trained run


@dataclass(frozen=True)
class LoadedRun:
    """A trained run read back (load_run).

    Attributes:
        path: the run folder. meta: its run.json (read_run_json). settings: its TrainSettings.
        method: the built method (train.method.Method) with the checkpoint's weights, in eval mode.
        objects: its classes, from `models`. stats: its training-set pose statistics.
        models: the BOP models folder used. checkpoint: the checkpoint file loaded.
    """

    path: Path
    meta: dict[str, Any]
    settings: TrainSettings
    method: Method
    objects: ObjectSet
    stats: PoseStatistics
    models: Path
    checkpoint: Path


def load_run(
    run_dir: str | Path,
    device: str | torch.device = "cpu",
    checkpoint: str = "best",
    models: str | Path | None = None,
    data: str | Path | None = None,
    n_points: int | None = None,
) -> LoadedRun:
    """The method of a run folder (best or last checkpoint), its classes and its run.json.

    Args:
        run_dir: a folder written by `python -m train ppn`.
        device: where the network runs.
        checkpoint: "best" (falls back to "last" when the run never validated) or "last".
        models, data: how the models folder is found (models_folder): an explicit one, the
            dataset being read, else the run's recorded one.
        n_points: model points per class (default: the run's eval_points).

    Raises:
        RunError: no run.json, no such checkpoint or no models folder, naming the path.
        WeightFileError (a ValueError): a checkpoint that is unreadable, of an older trainer, or of
            another architecture (load_checkpoint, load_method_state).
    """
    run = Path(run_dir)
    meta = read_run_json(run)
    path = checkpoint_path(run, checkpoint)
    if not path.exists() and checkpoint == "best":
        path = checkpoint_path(run, "last")
    if not path.exists():
        raise RunError(f"{path}: missing; the run has not saved a checkpoint yet")
    settings = TrainSettings.from_json(meta["settings"], str(run / RUN_JSON))
    spec = get_method(meta["method"])
    dev = resolve_device(device)
    folder = models_folder(models, data, meta)
    objects = load_object_set(folder, meta["obj_ids"], n_points or settings.eval_points, settings.seed)
    stats = PoseStatistics.from_json(meta["pose_statistics"])
    method = spec.build(meta["method_config"], MethodContext(settings, objects, stats, dev, str(folder)))
    load_method_state(method, load_checkpoint(path, "cpu")["model"], path)
    method.model.eval()
    return LoadedRun(run, meta, settings, method, objects, stats, folder, path)
