"""What a training session starts from (train.run.loop): a new run's scan of its training data, or a
resumed run's checks against its run.json.

A new run scans its training data once (the poses of every instance, without decoding images, for
the pose statistics; the first sample's input focal length; an online run draws its first epoch's
scene specs instead, rendering nothing), chooses its classes and method config and writes nothing
but the models folder of an online run. A resumed run must match its run.json: the method, the
settings (TrainSettings.changes_from), the online settings and the number of ranks; each mismatch
is a RunError that names the fields and what to do. Either way `start_run` returns a `RunStart`,
run.json's content for this session included.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train.data.decoded import ArraySample
from train.data.objects import ObjectSet, load_object_set
from train.data.pose_stats import PoseStatistics, pose_statistics
from train.data.streams import OnlineSource, ShardStream, StreamOptions
from train.data.transforms import InputResize
from train.method import MethodSpec
from train.run.jobs import TrainJob
from train.run.run_folder import RUN_JSON, RunError, models_folder, read_run_json, resolve_split

__all__ = ["ONLINE_POSE_SAMPLES", "RunStart", "TrainingData", "online_record", "start_run", "training_data"]

ONLINE_POSE_SAMPLES = 256  # specs drawn (not rendered) for an online run's pose statistics
Instances = list[tuple[int, np.ndarray, np.ndarray]]
_ONE_PROCESS = StreamOptions(rank=0, world_size=1)  # a scan reads every shard, whatever the rank


@dataclass(frozen=True)
class TrainingData:
    """A job's training and validation data as the loop reads it (`training_data`).

    Attributes:
        online: the OnlineSource, or None for shards.
        online_config: its scene config (synthgen.dataset.online.load_online_config), or None.
        online_meta: run.json's "online" (`online_record`), or None.
        where: how errors name the training data ("--data DIR" or "--online SCENE").
        train_split, val_split: the dataset splits read (train.run.run_folder.resolve_split).
    """

    online: OnlineSource | None
    online_config: Any
    online_meta: dict[str, Any] | None
    where: str
    train_split: str | None
    val_split: str | None


@dataclass(frozen=True)
class RunStart:
    """What a session trains from (`start_run`).

    Attributes:
        meta: run.json's content for this session: a resumed run's, with this session's settings and
            models folder; or a new run's.
        models_dir: the BOP models folder. objects: the run's classes. stats: its pose statistics.
        method_config: the method's config (run.json "method_config").
        train_samples: samples per epoch over all ranks.
        stored_workers: the --workers a resumed run was last trained with; None for a new run.
        data: the training data (TrainingData).
    """

    meta: dict[str, Any]
    models_dir: Path
    objects: ObjectSet
    stats: PoseStatistics
    method_config: dict[str, Any]
    train_samples: int
    stored_workers: int | None
    data: TrainingData

    @property
    def resumed(self) -> bool:
        """Whether the run folder held a run.json (a resume), rather than a new run."""
        return self.stored_workers is not None


def training_data(job: TrainJob) -> TrainingData:
    """The job's training data (an online scene loaded and recorded) and the splits it reads."""
    online = job.data if isinstance(job.data, OnlineSource) else None
    online_config, online_meta = None, None
    if online is not None:
        from synthgen.dataset.online import load_online_config

        online_config = load_online_config(online.scene, online.renderer)
        online_meta = online_record(online, online_config)
    where = str(online) if online is not None else f"--data {job.data}"
    train_split = None if online is not None else resolve_split(job.data, "train")
    val_split = resolve_split(job.val, "val") if job.val else None
    return TrainingData(online, online_config, online_meta, where, train_split, val_split)


def start_run(job: TrainJob, spec: MethodSpec, world_size: int) -> RunStart:
    """A resumed run's start from its run.json, or a new run's from a scan of its training data (module docstring).

    Raises:
        RunError: a run folder with another method, other settings or another number of ranks, no
            models, fewer training samples than one batch per rank; the message says what to do.
    """
    data = training_data(job)
    if (Path(job.out) / RUN_JSON).exists():
        return _resumed(job, spec, data, world_size)
    return _new_run(job, spec, data, world_size)


def _resumed(job: TrainJob, spec: MethodSpec, data: TrainingData, world_size: int) -> RunStart:
    out, settings = Path(job.out), job.settings
    meta = read_run_json(out)
    _check_resume(out / RUN_JSON, meta, spec, settings, data.online_meta, world_size)
    models_dir = models_folder(job.models, None if data.online is not None else job.data, meta)
    objects = load_object_set(models_dir, meta["obj_ids"], settings.eval_points, settings.seed)
    stats = PoseStatistics.from_json(meta["pose_statistics"])
    stored_workers = int(meta["settings"].get("num_workers", settings.num_workers))
    meta["settings"] = settings.to_json()
    meta["models"] = str(models_dir)
    config, n_train = meta["method_config"], int(meta["train_samples"])
    return RunStart(meta, models_dir, objects, stats, config, n_train, stored_workers, data)


def _check_resume(
    meta_path: Path,
    meta: dict[str, Any],
    spec: MethodSpec,
    settings: Any,
    online_meta: dict[str, Any] | None,
    world_size: int,
) -> None:
    """RunError when a run.json was written by another method, settings, online settings or rank count."""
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
    if int(meta.get("world_size", 1)) != world_size:
        raise RunError(
            f"{meta_path}: this run was trained on {meta.get('world_size', 1)} process(es), not "
            f"{world_size}; resume it with `torchrun --nproc_per_node {meta.get('world_size', 1)}` "
            "(or without torchrun for 1) or give a new --out"
        )


def _new_run(job: TrainJob, spec: MethodSpec, data: TrainingData, world_size: int) -> RunStart:
    settings, out, online = job.settings, Path(job.out), data.online
    size = spec.input_size(spec.new_config(settings, 1))
    if online is not None:
        from synthgen.dataset.online import write_models

        if job.models is None:
            write_models(online.cache or out, data.online_config)  # the cache's DIR/models, else RUN/models
        models_dir = models_folder(job.models, online.cache or out)
        images = int(data.online_meta["epoch_images"])
        instances, focal = _online_start(data.online_config, online.first_shard, images, size)
        n_train = images * (online.reuse + 1)
        most = data.online_config.objects.count[1]
    else:
        models_dir = models_folder(job.models, job.data)
        instances, n_train, most = _scan_instances(job.data, data.train_split, settings.on_error)
        focal = _input_focal(job.data, data.train_split, size, settings.on_error)
    if n_train < settings.batch_size * world_size:
        raise RunError(
            f"{data.where}: {n_train} training samples, fewer than one batch of {settings.batch_size} "
            f"on each of {world_size} rank(s)"
        )
    stats = pose_statistics(instances, focal)
    objects = load_object_set(models_dir, sorted(stats.counts), settings.eval_points, settings.seed)
    config = spec.new_config(settings, len(objects))
    meta = {
        "settings": settings.to_json(),
        "method": spec.name,
        "method_config": config,
        "obj_ids": objects.obj_ids,
        "class_names": objects.names,
        "pose_statistics": stats.to_json(),
        "train_samples": n_train,
        "max_objects": max(8, most),
        "data": None if online is not None else str(job.data),
        "online": data.online_meta,
        "val": None if job.val is None else str(job.val),
        "models": str(models_dir),
        "torch": torch.__version__,
        "world_size": world_size,
    }
    out.mkdir(parents=True, exist_ok=True)
    return RunStart(meta, models_dir, objects, stats, config, n_train, None, data)


def _scan_instances(source: str, split: str | None, on_error: str) -> tuple[Instances, int, int]:
    """(obj_id, R, t) of every training instance, the sample count and the most instances in one sample.

    Local shards are read without decoding images (gt.json only).
    """
    from synthgen.dataset import bop_io
    from synthgen.dataset.shards import iter_shard

    instances: Instances = []
    samples = most = 0
    stream = ShardStream(source, split=split, shuffle_shards=False, on_error=on_error, options=_ONE_PROCESS)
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
            options = dataclasses.replace(_ONE_PROCESS, max_objects=64)
            for sample in ShardStream([shard], shuffle_shards=False, on_error=on_error, options=options):
                real = np.flatnonzero(sample.valid.numpy())
                for i in real:
                    R, t = sample.R[i].double().numpy(), sample.t[i].double().numpy()
                    instances.append((int(sample.obj_ids[i]), R, t))
                samples, most = samples + 1, max(most, len(real))
    return instances, samples, most


def _input_focal(source: str, split: str | None, size: int | None, on_error: str) -> float:
    """sqrt(f_x f_y) of the first training sample's K after the resize to the network input (None: as stored)."""
    options = dataclasses.replace(_ONE_PROCESS, transform=None if size is None else InputResize(size))
    stream = ShardStream(source, split=split, shuffle_shards=False, on_error=on_error, options=options)
    K = next(iter(stream)).K
    return float((K[0, 0] * K[1, 1]).sqrt())


def _online_start(config: Any, first_shard: int, images: int, size: int | None) -> tuple[Instances, float]:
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
        K = InputResize(size)(ArraySample("", blank, K)).K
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
