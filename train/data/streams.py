"""Stream bop-webdataset shards into PyTorch: per-sample tensors and a DataLoader of batches.

`ShardStream` is an IterableDataset over the shards of a dataset (a local folder written
by `synthgen render`, a list of shard files, or WebDataset URLs and brace patterns). Each
epoch the shard list is put in an order drawn from (seed, epoch) only, so every rank and
worker agrees on it, and then dealt out round-robin to the global workers
(rank * num_workers + worker_id): every sample is read exactly once per epoch over all
ranks and workers. Splitting is by shard, so ranks and workers get whole shards (a worker
with no shard yields nothing; ranks may get different sample counts, so train.run.loop ends an
epoch on every rank when the first runs out: train.run.distributed.batches_on_every_rank). The
rank and world size are torch.distributed's when its process group is started (torchrun),
else given, else 0 and 1.

`OnlineStream` (`--online SCENE.yaml`) yields samples rendered while training instead: drawn,
rendered and encoded on the shard writer's own path (synthgen.dataset.online), so a sample is
what ShardStream would yield for the same key of a rendered dataset. Both share the per-sample
path below (transform, `sample_to_tensors`, sample_hook), the epoch and the rank/worker dealing.

A sample becomes fixed-size tensors (train.data.batch.TensorSample: the instances padded to `max_objects`),
and the loader's batches are train.data.batch.Batch (collate_samples). What the two streams share
(the seed, epoch, instance slots, masks, the rank and world size, the transform and sample hook)
is one `StreamOptions`.

`make_loader` is the trainer's one DataLoader builder: training, validation, evaluation, the
benchmarks and the tests all read through it (a run's settings give its arguments:
train.run.run_folder.TrainSettings.loader_kwargs).
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import multiprocessing.context
import multiprocessing.util
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from synthgen.core.processes import exit_with_parent
from synthgen.dataset.manifest import dataset_shards
from synthgen.dataset.online import (
    ONLINE_FIRST_SHARD,
    OnlineCache,
    SceneConfig,
    VariantVerdicts,
    load_online_config,
    online_seed_path,
    prepare_cache,
)
from synthgen.dataset.sample_maker import SampleMaker
from synthgen.dataset.shards import ON_ERROR, SampleError, SkippedSamples, decode_sample, iter_shard
from train.data.batch import TensorSample, collate_samples, sample_to_tensors
from train.data.decoded import ArraySample, array_sample
from train.data.transforms import InputResize, OnlineAugment

__all__ = [
    "OnlineSource",
    "OnlineStream",
    "SampleHook",
    "ShardStream",
    "StreamOptions",
    "Transform",
    "make_loader",
    "single_threaded_worker",
]


def _is_local(shard: str) -> bool:
    """A plain path to an existing file (no URL scheme): read with tarfile, not WebDataset."""
    return urlparse(shard).scheme == "" and Path(shard).is_file()


def _resolve_shards(source: str | Path | Sequence[str | Path], split: str | None) -> list[str]:
    if isinstance(source, str | Path) and Path(source).is_dir():
        return [str(entry.path) for entry in dataset_shards(source, split)]
    if split is not None:
        raise ValueError(f"split={split!r} needs a dataset folder as source, got {source!r}")
    if isinstance(source, Path):
        items: Iterable[str] = [str(source)]
    elif isinstance(source, str):
        from webdataset.shardlists import expand_urls  # braces and "::"-joined lists

        items = expand_urls(source)
    else:
        items = [str(s) for s in source]
    shards = list(items)
    if not shards:
        raise ValueError(f"no shards in source {source!r}")
    return shards


_log = logging.getLogger("train.data.streams")

Transform = Callable[[ArraySample, np.random.Generator], ArraySample]  # StreamOptions.transform
SampleHook = Callable[[TensorSample, np.random.Generator], TensorSample]  # StreamOptions.sample_hook


@dataclass(frozen=True)
class StreamOptions:
    """What ShardStream and OnlineStream share: how a sample becomes tensors, and where this process reads.

    Attributes:
        seed: the seed of the shard order, the shuffles and the augmentation.
        epoch: the first epoch; change it with the stream's `set_epoch`, also with persistent workers.
        decode_masks: also yield masks and masks_visib, (max_objects, H, W) bool.
        max_objects: M, the instance slots per sample.
        rank, world_size: this process's place among distributed ranks; default: from
            torch.distributed when it is initialised, else 0 and 1.
        transform: optional ``f(sample, rng) -> sample`` applied to each decoded sample
            (train.data.decoded.ArraySample) before it becomes tensors (e.g.
            train.data.transforms.OnlineAugment or a resize); rng is a numpy Generator seeded by
            (seed, epoch, global worker) for ShardStream, so a given epoch and worker layout always
            augment the same way (exact resume); OnlineStream's seeding is its own.
        sample_hook: optional ``f(sample, rng) -> sample`` applied to each sample's tensors
            (train.data.batch.TensorSample, after `sample_to_tensors`), with a generator seeded like the
            transform's: where a method adds fields made from the sample (TensorSample.extras), in the worker
            (train.marn.refine_samples.RefineSamples renders MARN's crops there).

    Raises:
        ValueError: max_objects < 1, or a bad rank and world size.
    """

    seed: int = 0
    epoch: int = 0
    decode_masks: bool = False
    max_objects: int = 8
    rank: int | None = None
    world_size: int | None = None
    transform: Transform | None = None
    sample_hook: SampleHook | None = None

    def __post_init__(self) -> None:
        if self.max_objects < 1:
            raise ValueError(f"max_objects must be >= 1, got {self.max_objects}")
        rank, world_size = self.rank, self.world_size
        if (rank is None) != (world_size is None):
            raise ValueError(f"give both rank and world_size or neither, got rank={rank}, world_size={world_size}")
        if world_size is not None and not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank}")


class _SampleStream(IterableDataset):
    """What ShardStream and OnlineStream share: one sample's path from members to tensors, the epoch
    (shared memory, so `set_epoch` in the main process reaches persistent workers), and this
    worker's place among all ranks' DataLoader workers (StreamOptions)."""

    def __init__(self, options: StreamOptions):
        super().__init__()
        self.options = options
        self.seed = int(options.seed)
        rank, world_size = options.rank, options.world_size
        self._explicit_rank = None if rank is None else (int(rank), int(world_size))
        self._rank_world = self._explicit_rank or _distributed_rank_world() or (0, 1)
        self._epoch = multiprocessing.RawValue("q", int(options.epoch))

    @property
    def epoch(self) -> int:
        """The epoch the next iteration reads."""
        return int(self._epoch.value)

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch (the shard and sample order) for the next iteration, before `iter(loader)`."""
        self._epoch.value = int(epoch)

    def _worker_place(self) -> tuple[int, int, int, int]:
        """(global worker, all workers, this rank's worker id, this rank's workers): global worker =
        rank * num_workers + worker_id."""
        info = get_worker_info()
        worker_id, num_workers = (0, 1) if info is None else (info.id, info.num_workers)
        rank, world = self._explicit_rank or _distributed_rank_world() or self._rank_world
        return rank * num_workers + worker_id, world * num_workers, worker_id, num_workers

    def _needed(self, fields: dict[str, Any]) -> dict[str, Any]:
        """The members this stream uses: depth is never returned, masks only with decode_masks (decoding
        them is most of the cost of a sample otherwise)."""
        unused = ("depth.png",) if self.options.decode_masks else ("depth.png", "mask.json", "mask_visib.json")
        return {k: v for k, v in fields.items() if k not in unused}

    def _tensors(self, sample: ArraySample, source: str, rng: np.random.Generator) -> TensorSample:
        options = self.options
        if options.transform is not None:
            sample = options.transform(sample, rng)
        tensors = sample_to_tensors(sample, options.max_objects, options.decode_masks, source)
        return tensors if options.sample_hook is None else options.sample_hook(tensors, rng)


class ShardStream(_SampleStream):
    """The samples of a bop-webdataset, once per epoch over all ranks and DataLoader workers.

    Args:
        source: a dataset folder (DIR/dataset.json, or a folder of shard-*.tar), a list of
            shard files, or WebDataset URLs: a string (brace pattern, "::"-joined) or a
            list ("http://...", "pipe:curl -s ...", "file:..."). Plain existing files are
            read with tarfile (synthgen.dataset.shards.iter_shard), anything else with WebDataset.
        split: the dataset's split ("train", "val", "" for none); folders only; None: all.
        shuffle_shards: put the shards in an order drawn from (seed, epoch) each epoch.
        shuffle_buffer: shuffle samples through an in-memory buffer of this many samples
            per worker (seeded by seed, epoch and the worker); 0: file order.
        on_error: a bad sample or shard (synthgen.dataset.shards.ShardError: links, unsafe
            names, oversize members, bad JSON, NaN poses, ...): "raise" (default) stops the epoch
            with an error naming the shard, key and member; "skip" leaves the sample out (or the
            rest of a corrupt shard) and counts it: `skipped` is the total over all workers, and
            each worker logs its count (logger "train.data.streams", a warning) at the end of its
            epoch (`python -m train --on-error`; the workers get it with the stream).
        options: the seed, first epoch, instance slots, masks, rank, transform and sample hook
            (StreamOptions).

    Raises:
        ValueError: no shards, a split with a non-folder source, or a bad argument.
    """

    def __init__(
        self,
        source: str | Path | Sequence[str | Path],
        split: str | None = None,
        shuffle_shards: bool = True,
        shuffle_buffer: int = 0,
        on_error: str = "raise",
        options: StreamOptions = StreamOptions(),
    ):
        super().__init__(options)
        if shuffle_buffer < 0:
            raise ValueError(f"shuffle_buffer must be >= 0, got {shuffle_buffer}")
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error: {on_error!r} (expected one of {', '.join(ON_ERROR)})")
        self.on_error = on_error
        self.shards = _resolve_shards(source, split)
        self.shuffle_shards = shuffle_shards
        self.shuffle_buffer = int(shuffle_buffer)
        # samples and shards skipped, over all workers (shared memory, like the epoch)
        self._skipped = multiprocessing.Value("q", 0)

    @property
    def skipped(self) -> int:
        """Bad samples plus corrupt shards left out so far under on_error="skip" (all workers)."""
        return int(self._skipped.value)

    def skip_batches(self, batches: int, batch_size: int, num_workers: int) -> int:
        """Resume inside an epoch: the batches the caller must read and discard itself (all of them).

        A shard's samples are only reached by reading it, so the loop reads the epoch's first
        `batches` batches again and drops them (OnlineStream skips by arithmetic instead).
        """
        return int(batches)

    def shard_order(self, epoch: int | None = None) -> list[str]:
        """All shards in the order of `epoch` (default: the current one), before splitting."""
        epoch = self.epoch if epoch is None else epoch
        if not self.shuffle_shards:
            return list(self.shards)
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.shards))
        return [self.shards[i] for i in order]

    def _worker_shards(self, epoch: int) -> tuple[list[str], int]:
        global_worker, total, _, _ = self._worker_place()
        return self.shard_order(epoch)[global_worker::total], global_worker

    def _decoded(self, shards: list[str], rng: np.random.Generator, skipped: SkippedSamples) -> Iterator[TensorSample]:
        for shard in shards:
            if _is_local(shard):
                samples = ((key, fields, f"{shard}:{key}") for key, fields in iter_shard(shard, skipped.handle))
            else:
                import webdataset as wds

                # One URL at a time, splitting done above: WebDataset must not split again.
                stream = wds.WebDataset([shard], shardshuffle=False, nodesplitter=None, workersplitter=None)
                samples = ((None, fields, f"{shard}:{fields['__key__']}") for fields in stream)
            for key, fields, source in samples:
                try:
                    decoded = decode_sample(self._needed(fields), source=source, key=key)
                    sample = self._tensors(array_sample(decoded), source, rng)
                except SampleError as exc:
                    skipped.handle(exc)
                    continue
                yield sample

    def _count(self, skipped: SkippedSamples, epoch: int, global_worker: int) -> None:
        """Add this worker's skips to the shared total and log them."""
        if not skipped:
            return
        with self._skipped.get_lock():
            self._skipped.value += skipped.samples + skipped.shards
        _log.warning("epoch %d, worker %d: %s", epoch, global_worker, skipped.summary())

    def __iter__(self) -> Iterator[TensorSample]:
        epoch = self.epoch
        shards, global_worker = self._worker_shards(epoch)
        skipped = SkippedSamples(self.on_error)
        try:
            yield from self._shuffled(shards, epoch, global_worker, skipped)
        finally:
            self._count(skipped, epoch, global_worker)

    def _shuffled(
        self, shards: list[str], epoch: int, global_worker: int, skipped: SkippedSamples
    ) -> Iterator[TensorSample]:
        samples = self._decoded(shards, np.random.default_rng([self.seed, epoch, global_worker, 2]), skipped)
        if self.shuffle_buffer <= 1:
            yield from samples
            return
        rng = np.random.default_rng([self.seed, epoch, global_worker, 1])
        buffer: list[TensorSample] = []
        for sample in samples:
            if len(buffer) < self.shuffle_buffer:
                buffer.append(sample)
                continue
            i = int(rng.integers(len(buffer)))
            buffer[i], sample = sample, buffer[i]
            yield sample
        for i in rng.permutation(len(buffer)):
            yield buffer[i]


@dataclass(frozen=True)
class OnlineSource:
    """Training data made while training (`--online SCENE.yaml`): what OnlineStream is built from.

    Attributes:
        scene: a scene YAML path (a SceneConfig, synthgen.dataset.online.load_online_config, for an
            OnlineStream alone: a run records the scene file).
        epoch_images: fresh images per epoch (default: the scene's output.images).
        first_shard: the first virtual shard (default ONLINE_FIRST_SHARD = 1,000,000, beyond the
            shards of any dataset rendered from the same scene and seed; 0 gives a render's keys).
        renderer: "mitsuba" (default) or "blender", replacing the scene's render.renderer.
        reuse: R; after each fresh sample, R samples drawn at random (seeded by seed, epoch and
            worker) from a per-worker buffer of recent fresh ones (OnlineStream's reuse_buffer), each
            with a fresh augmentation: an epoch yields epoch_images * (R + 1) samples. The buffer
            starts empty on every iteration, so after a resume too.
        cache: also write what is rendered to this folder as complete shards
            (synthgen.dataset.online.OnlineCache; `synthgen check` passes on it), or None.
    """

    scene: str | Path | SceneConfig
    epoch_images: int | None = None
    first_shard: int = ONLINE_FIRST_SHARD
    renderer: str = "mitsuba"
    reuse: int = 0
    cache: str | None = None

    def __str__(self) -> str:
        return f"--online {self.scene}"


class OnlineStream(_SampleStream):
    """Samples rendered while training, on the shard writer's own path (synthgen.dataset.online).

    Image n of epoch e is sample j of virtual shard v (synthgen.dataset.online.online_seed_path:
    v = first_shard + e * S + n // shard_size, S = ceil(epoch_images / shard_size)), drawn with
    SceneSampler.sample(v, j), made by produce_sample and encoded by sample_members exactly as a
    `synthgen render` shard task does, then decoded by decode_sample like a shard member: what it
    yields for a key is what ShardStream yields for that key of a rendered dataset. Images are
    dealt round-robin to the global workers (rank * num_workers + worker_id takes n = that,
    that + all workers, ...), so no two workers and no two epochs make the same key, and every
    renderer has the same share. Each worker builds its own sampler and renderer on its first
    iteration and keeps them for later epochs (persistent workers); they are closed when the
    worker exits. The augmentation (transform, sample_hook) of a fresh sample is seeded by
    (seed, v, j), so it does not depend on the worker layout or on a resume.

    Args:
        source: the scene and how it is rendered (OnlineSource).
        options: as ShardStream's (StreamOptions).
        reuse_buffer: the fresh samples a worker keeps for reuse (source.reuse).
        renderer_verdicts: Mitsuba's variant verdicts (synthgen.dataset.online.settle_renderer_probes),
            so each worker's renderer starts without probing; None: each probes for itself.

    Raises:
        ValueError: a bad argument, a scene file that does not load, or a cache folder that
            holds another dataset (the message names it).
    """

    def __init__(
        self,
        source: OnlineSource,
        options: StreamOptions = StreamOptions(),
        reuse_buffer: int = 64,
        renderer_verdicts: VariantVerdicts | None = None,
    ):
        super().__init__(options)
        self.config = load_online_config(source.scene, source.renderer)
        self.renderer_verdicts = renderer_verdicts
        epoch_images, first_shard, reuse = source.epoch_images, source.first_shard, source.reuse
        self.epoch_images = self.config.output.images if epoch_images is None else int(epoch_images)
        if self.epoch_images < 1:
            raise ValueError(f"epoch_images must be >= 1, got {epoch_images}")
        if first_shard < 0:
            raise ValueError(f"first_shard must be >= 0, got {first_shard}")
        if reuse < 0 or reuse_buffer < 1:
            raise ValueError(f"reuse must be >= 0 and reuse_buffer >= 1, got {reuse} and {reuse_buffer}")
        self.first_shard = int(first_shard)
        self.reuse = int(reuse)
        self.reuse_buffer = int(reuse_buffer)
        self.cache = None if source.cache is None else Path(source.cache)
        if self.cache is not None:
            prepare_cache(self.cache, self.config, self.first_shard)
        # (epoch, batches, batch_size, num_workers) of a resume inside an epoch (skip_batches), shared
        # like the epoch so that persistent workers see it.
        self._skip = multiprocessing.RawArray("q", 4)
        self._skip[0] = -1
        self._maker: SampleMaker | None = None
        self._cache_writer: OnlineCache | None = None
        self._owner = -1

    @property
    def epoch_samples(self) -> int:
        """Samples one epoch yields over all workers: epoch_images * (reuse + 1)."""
        return self.epoch_images * (self.reuse + 1)

    def skip_batches(self, batches: int, batch_size: int, num_workers: int) -> int:
        """Resume inside the current epoch after `batches` batches without rendering them; returns 0.

        A DataLoader over an IterableDataset takes batch b from worker b % W (W = num_workers, 1
        for none), each batch `batch_size` consecutive samples of that worker, so worker w has
        yielded ((batches - w + W - 1) // W) * batch_size samples, of which ceil(that / (R + 1))
        fresh ones: it starts at the next fresh image, found by index arithmetic. Call it after
        `set_epoch` and before `iter(loader)`; it applies to that epoch only.
        """
        self._skip[:] = [self.epoch, int(batches), int(batch_size), max(1, int(num_workers))]
        return 0

    def _fresh_skipped(self, epoch: int, worker_id: int, num_workers: int) -> int:
        skip_epoch, batches, batch_size, workers = self._skip[:]
        if skip_epoch != epoch or batches <= 0:
            return 0
        if workers != num_workers:
            raise RuntimeError(
                f"OnlineStream.skip_batches was given num_workers={workers}, the DataLoader has {num_workers}"
            )
        yielded = (batches - worker_id + num_workers - 1) // num_workers * batch_size
        return -(-yielded // (self.reuse + 1))

    def _worker_maker(self) -> SampleMaker:
        """This process's renderer (and cache writer), built on first use; a forked copy builds its own."""
        if self._maker is None or self._owner != os.getpid():
            self._maker = SampleMaker(self.config, self.renderer_verdicts)
            self._cache_writer = None
            if self.cache is not None:
                self._cache_writer = OnlineCache(self.cache, self.config, self.first_shard)
            self._owner = os.getpid()
            multiprocessing.util.Finalize(self, _close_online, (self._maker, self._cache_writer), exitpriority=10)
        return self._maker

    def close(self) -> None:
        """Close this process's renderer and drop its partial cache shard (also done at exit)."""
        if self._owner == os.getpid() and self._maker is not None:
            _close_online(self._maker, self._cache_writer)
        self._maker, self._cache_writer = None, None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_maker"], state["_cache_writer"], state["_owner"] = None, None, -1
        return state

    def __iter__(self) -> Iterator[TensorSample]:
        epoch = self.epoch
        global_worker, total, worker_id, num_workers = self._worker_place()
        maker = self._worker_maker()
        size = self.config.output.shard_size
        start = global_worker + self._fresh_skipped(epoch, worker_id, num_workers) * total
        reuse_rng = np.random.default_rng([self.seed, epoch, global_worker, 3])
        buffer: list[ArraySample] = []
        for n in range(start, self.epoch_images, total):
            shard, index = online_seed_path(self.first_shard, epoch, n, self.epoch_images, size)
            made = maker.render_sample(shard, index)
            key, members = made.key, made.members
            if self._cache_writer is not None:
                self._cache_writer.add(key, members)
            fields = {name[len(key) + 1 :]: data for name, data in members.items()}
            source = f"online:{key}"
            decoded = array_sample(decode_sample(self._needed(fields), source=source, key=key))
            yield self._tensors(decoded, source, np.random.default_rng([self.seed, shard, index]))
            if not self.reuse:
                continue
            if len(buffer) < self.reuse_buffer:
                buffer.append(decoded)
            else:
                buffer[int(reuse_rng.integers(len(buffer)))] = decoded
            for _ in range(self.reuse):
                again = buffer[int(reuse_rng.integers(len(buffer)))]
                yield self._tensors(again, f"online:{again.key} (reused)", reuse_rng)


def _close_online(maker: SampleMaker, cache: OnlineCache | None) -> None:
    if cache is not None:
        cache.close()
    maker.close()


def _distributed_rank_world() -> tuple[int, int] | None:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return None


def make_loader(
    source: str | Path | Sequence[str | Path] | OnlineSource,
    batch_size: int,
    num_workers: int,
    *,
    split: str | None = None,
    shuffle_shards: bool = True,
    shuffle_buffer: int = 0,
    on_error: str = "raise",
    options: StreamOptions = StreamOptions(),
    input_size: int | None = None,
    augment: bool = False,
    drop_last: bool = False,
    pin_memory: bool | None = None,
    prefetch_factor: int = 4,
) -> DataLoader:
    """A DataLoader of train.data.batch.Batch over a ShardStream of `source` (an OnlineSource: an OnlineStream).

    With workers, this process's cv2 runs on one thread from here on, and so does each worker's
    cv2 and torch (single_threaded_worker): the training step's threads have the cores.
    Workers are persistent when num_workers > 0 (call `loader.dataset.set_epoch(e)` before each
    `iter(loader)`; an OnlineStream's are spawned processes); each prefetches `prefetch_factor`
    batches, and dies with the process that made the loader, also one killed outright
    (synthgen.core.processes.exit_with_parent). pin_memory defaults to whether CUDA is available.

    Args:
        source, split, shuffle_shards, shuffle_buffer, on_error, options: as ShardStream's; an
            OnlineSource gives an OnlineStream (split, the shuffles and on_error do not apply: its
            samples are drawn fresh and rendered, not read).
        batch_size, num_workers, drop_last: as torch's DataLoader.
        input_size: resize every image to input_size x input_size with K updated
            (train.data.transforms.InputResize), so each sample also has K_source; None: as stored.
        augment: with input_size, train.data.transforms.OnlineAugment (crop-zoom and colour jitter,
            then the resize) instead of the plain resize.

    Raises:
        ValueError: augment without input_size, or input_size together with options.transform.
    """
    if input_size is not None:
        if options.transform is not None:
            raise ValueError("make_loader: give input_size or transform, not both")
        transform = OnlineAugment(input_size) if augment else InputResize(input_size)
        options = dataclasses.replace(options, transform=transform)
    elif augment:
        raise ValueError("make_loader: augment=True needs input_size (the network input the crop is resized to)")
    if isinstance(source, OnlineSource):  # drawn fresh: nothing to split or shuffle
        if num_workers > 0:
            from synthgen.dataset.online import settle_renderer_probes

            verdicts = settle_renderer_probes(source.renderer)  # for the spawned workers' renderers
        else:
            verdicts = None
        dataset: ShardStream | OnlineStream = OnlineStream(source, options, renderer_verdicts=verdicts)
    else:
        dataset = ShardStream(source, split, shuffle_shards, shuffle_buffer, on_error, options)
    workers = num_workers > 0
    if workers:
        import cv2

        cv2.setNumThreads(1)  # forked workers inherit it (single_threaded_worker); the trainer's cv2 is light
    # Online workers render: spawned, not forked, so a renderer never inherits the parent's CUDA
    # context (torch on the GPU) or a half-initialised renderer library; each starts clean, and
    # deaf to Ctrl-C (_RendererContext).
    context = _RendererContext() if workers and isinstance(dataset, OnlineStream) else None
    return DataLoader(
        dataset,
        multiprocessing_context=context,
        batch_size=batch_size,
        num_workers=num_workers,
        collate_fn=collate_samples,
        pin_memory=torch.cuda.is_available() if pin_memory is None else pin_memory,
        drop_last=drop_last,
        persistent_workers=workers,
        prefetch_factor=prefetch_factor if workers else None,
        worker_init_fn=_worker_started if workers else None,
    )


_FEEDER_WAIT_S = 10.0  # at most this long a stopping online worker waits for its last batch to be sent


class _RendererProcess(multiprocessing.context.SpawnProcess):
    """A spawned online DataLoader worker: it never takes a SIGINT (the trainer stops it), and it
    ends only once its last batch has left (`run`).

    Ctrl-C sends SIGINT to the terminal's whole process group, so also to every worker. There the
    KeyboardInterrupt lands inside whatever library call is running: a C++ module's initialisation
    (torch's or drjit's while a worker starts: "terminate called after throwing an instance of
    'pybind11::error_already_set'", nanobind aborts, tracebacks), Mitsuba's render (which catches
    SIGINT itself, cancels the render and warns), Blender's. torch's worker loop swallows it and the
    worker exits through the half-done library. The trainer, interrupted too, saves its checkpoint
    and ends its workers in order (the DataLoader's shutdown: each finishes its sample, closes its
    renderer and exits normally).

    The worker is started with SIGINT blocked in the starting thread: the child keeps the mask
    across exec and hands it to every thread it starts (drjit's and Blender's pools too), so no
    thread of it ever receives SIGINT (what CPython does for its resource tracker). The trainer's
    own SIGINT is held back for that moment (or taken by another of its threads), never lost.
    """

    def start(self) -> None:
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            super().start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)

    def run(self) -> None:
        """torch's worker loop, then a wait for the feeder thread of the worker's result queue.

        A stopping worker's loop ends with data_queue.cancel_join_thread() and close(): nothing
        joins the queue's feeder thread, which may still be pickling the last batch, inside torch's
        C++ storage sharing (THPStorage_shareFd) with the GIL released. If the interpreter finalizes
        meanwhile, Python ends that thread with pthread_exit as it takes the GIL back, and the forced
        unwind through torch's noexcept frame is std::terminate: "terminate called without an active
        exception", the worker killed by SIGABRT (seen in a core dump of a worker stopped just as it
        finished a render). close() has queued the feeder's sentinel, so it ends once the batch is
        written. The wait is bounded: the trainer ends a worker still alive 5 s after asking
        (SIGTERM, which torch's worker handler turns into _exit, no finalization).
        """
        try:
            super().run()
        finally:
            deadline = time.monotonic() + _FEEDER_WAIT_S
            for thread in threading.enumerate():
                if thread.name == "QueueFeederThread":  # multiprocessing.queues.Queue's feeder
                    thread.join(max(0.0, deadline - time.monotonic()))


class _RendererContext(multiprocessing.context.SpawnContext):
    """The spawn context whose processes are _RendererProcess (the online DataLoader workers)."""

    Process = _RendererProcess


def _worker_started(worker_id: int) -> None:
    # A trainer stopped by a signal ends its workers itself; one killed outright (SIGKILL, out of
    # memory) would leave them rendering or reading as orphans: the kernel ends them with it.
    exit_with_parent()
    single_threaded_worker()


def single_threaded_worker() -> None:
    """One thread for OpenCV and torch in this process: what a DataLoader worker runs at its start.

    A worker decodes and augments one sample at a time beside the training step's threads
    (train.run.threads); cv2's and torch's own pools there would only compete with them for the cores.
    cv2 is changed only where it is not at 1 already: in a forked worker whose parent had started
    cv2's thread pool, cv2.setNumThreads hangs (it waits on the parent's pool threads, which the
    child does not have), so make_loader sets the parent's to 1 before it forks.
    """
    import cv2

    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)
    torch.set_num_threads(1)
