"""One shard as a unit of work: the task, what rendering it returns, and the renderer process state that runs it.

Images are numbered 0..N-1 and cut into shards of `shard_size`; shard s holds images
s*K .. s*K+K-1, and sample j of shard s is drawn from (seed, s, j), so a shard is an
independent unit of work whose content does not depend on which process renders it or how
many there are. A renderer process (a local pool's worker, synthgen.dataset.render_pool, or a
Ray worker, synthgen.dataset.ray_backend) builds its SampleMaker once (`init_worker`) and keeps
it for every later shard; `render_shard` writes one shard under a temporary name and renames it
when complete (synthgen.dataset.shards.ShardWriter). The driver (synthgen.dataset.pipeline)
books what each task returns.

Hooks: a `ShardHooks` given to the run reaches every renderer process (an argument of the pool
initializer and of each Ray task) and is called at three points of each shard: "render" (before
a sample is rendered: the shard's temporary file holds the earlier samples), "write" (all samples
added, before the shard is finished, fsynced and renamed) and "rename" (right after the rename,
before the driver books the shard). The default does nothing; tests/fault_hooks.py kills or ends
the process at one of them, to check what a run survives.
"""

from __future__ import annotations

import multiprocessing
import signal
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

from synthgen.assets.measure import CollisionMeshError
from synthgen.core.processes import exit_with_parent
from synthgen.dataset.disk_full import disk_full_as_error
from synthgen.dataset.sample_maker import SampleMaker
from synthgen.render.mitsuba_variants import VariantVerdicts
from synthgen.scene.config import SceneConfig, config_hash

if TYPE_CHECKING:  # types only: the shard writer loads when a shard is rendered
    from synthgen.dataset.shards import ShardRecord

__all__ = [
    "MAX_TRIES",
    "NON_RETRYABLE",
    "Booking",
    "HookPoint",
    "RenderJob",
    "RendererDied",
    "ShardHooks",
    "ShardResult",
    "ShardTask",
    "init_worker",
    "render_shard",
]

MAX_TRIES = 3  # tries of a shard (and pool breaks no shard is blamed for) before the run gives it up
NON_RETRYABLE: tuple[type[BaseException], ...] = (CollisionMeshError,)  # they recur: the run stops at once

HookPoint = Literal["render", "write", "rename"]


class ShardHooks:
    """Called by a renderer process at fixed points of each shard (module docstring); picklable.

    Each renderer process holds its own copy, made when the process starts (for Ray: when its
    first task of the run arrives), so a subclass may count what that process has done.
    """

    def at(self, point: HookPoint, shard: int) -> None:
        """This process is at `point` of global shard `shard`; the default does nothing."""


@dataclass(frozen=True)
class ShardTask:
    """One shard to render: global index (seeds), split and file name, sample count."""

    shard: int
    split: str
    name: str
    samples: int
    first_image: int


@dataclass(frozen=True)
class ShardResult:
    """A rendered shard: its file record, its keys in file order, and what its samples report."""

    task: ShardTask
    record: ShardRecord
    keys: list[str]
    skipped_backgrounds: int
    render_info: dict[str, Any]  # the last sample's RenderResult.info, as the manifest's "render_info"


@dataclass(frozen=True)
class RenderJob:
    """What one `synthgen render` run renders, where, and on how many renderer processes.

    Attributes:
        config: the scene config.
        out: the dataset folder.
        workers: renderer processes (local), or concurrent tasks on Ray (0 = all CPUs).
        progress: show a progress bar.
        ray_address: the Ray cluster to run the shard tasks on; None: local processes.
        hooks: called by the renderer processes at each shard's hook points.
    """

    config: SceneConfig
    out: Path
    workers: int = 1
    progress: bool = True
    ray_address: str | None = None
    hooks: ShardHooks = field(default_factory=ShardHooks)


class RendererDied(RuntimeError):
    """The renderer process writing a shard died (the driver's record of it, for the summary)."""


class Booking(Protocol):
    """What a backend reports finished shard tasks to (the driver's manifest and summary)."""

    def book(self, task: ShardTask, result: ShardResult | BaseException) -> bool:
        """Record one finished task; False when it failed and should run again."""
        ...

    def count_unblamed_retry(self) -> None:
        """A renderer process died outside any shard: the shards in flight run again."""
        ...


@dataclass
class _Worker:
    digest: str  # config_hash of the config the maker was built for
    maker: SampleMaker
    hooks: ShardHooks


_worker: _Worker | None = None  # this renderer process's state


def init_worker(
    config: SceneConfig,
    hooks: ShardHooks,
    verdicts: VariantVerdicts | Callable[[], VariantVerdicts] | None = None,
) -> None:
    """Build this process's SampleMaker for `config` (kept for every later shard; again only for another config).

    Args:
        config: the scene config.
        hooks: kept with the maker (module docstring).
        verdicts: Mitsuba's variant verdicts from the driver, or a function waiting for them
            (SampleMaker); None: the renderer probes what it needs.
    """
    global _worker
    digest = config_hash(config)
    if _worker is not None and _worker.digest == digest:
        return
    if multiprocessing.parent_process() is not None:
        exit_with_parent()
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle
    if _worker is not None:
        _worker, previous = None, _worker
        previous.maker.close()
    _worker = _Worker(digest, SampleMaker(config, verdicts), hooks)


def render_shard(task: ShardTask, out_dir: str) -> ShardResult:
    """Render `task`'s shard into OUT_DIR[/split]/name with this process's maker (`init_worker` first).

    Raises:
        DiskFullError: the disk (or a file size limit) is full; the partial shard is removed.
    """
    from synthgen.dataset.shards import ShardWriter

    if _worker is None:
        raise RuntimeError("render_shard before init_worker in this process")
    maker, hooks = _worker.maker, _worker.hooks
    folder = Path(out_dir) / task.split if task.split else Path(out_dir)
    keys, skipped, info = [], 0, {}
    with disk_full_as_error(folder / task.name), ShardWriter(folder / task.name) as writer:
        for j in range(task.samples):
            hooks.at("render", task.shard)
            made = maker.render_sample(task.shard, j)
            writer.add(made.key, made.members)
            keys.append(made.key)
            skipped += int(made.sample.background_skipped)
            info = made.sample.render_info
        hooks.at("write", task.shard)
        record = writer.close()
    hooks.at("rename", task.shard)
    return ShardResult(task, record, keys, skipped, info)
