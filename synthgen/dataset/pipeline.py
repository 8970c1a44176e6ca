"""`synthgen render`: the driver. Plans the shards, resumes, runs the shard tasks, books them, writes the manifest.

Images are numbered 0..N-1 and cut into shards of `shard_size` (`plan_shards`); each shard is
an independent unit of work (synthgen.dataset.shard_task). Splits take whole shards (the first
ones go to the first split). The tasks run on a local pool of renderer processes
(synthgen.dataset.render_pool) or on a Ray cluster (synthgen.dataset.ray_backend).

A shard is written under a temporary name and renamed when complete; the manifest
(dataset.json) records it with its sha256 only after that. A killed run leaves
temporary files, which the next identical command removes before it renders the
missing shards, and at most a shard per renderer renamed but not booked (Faults, below).
The folder's lock (synthgen.core.folder_lock) refuses a second concurrent run into it.
A failed shard is retried (MAX_TRIES in all), except for errors that would recur on
every try (NON_RETRYABLE: a class mesh that cannot be collision-tested), which stop the
run at once.

Stopping: SIGTERM (`kill`, a batch scheduler, a container stop) stops a run as Ctrl-C does:
the driver ends its renderer processes, books the complete shards, removes the partial
ones and marks the manifest "incomplete"; the same command resumes. A renderer process
also dies with the driver when the driver is killed outright (SIGKILL, an out-of-memory
kill: synthgen.core.processes.exit_with_parent), so no run leaves renderers behind.

Faults (docs: "what happens when ..."):
- A run killed outright (SIGKILL, a power cut) leaves temporary files, which the next run
  removes, and perhaps a shard renamed into place that the manifest does not book yet. The
  next run books such a shard only after reading it back whole (every sample decodes, the
  keys are exactly the shard's) and only when it resumes this config's manifest; any other
  shard file is rendered again and replaced. So no sample is lost or written twice.
- A full disk (ENOSPC, EDQUOT, or EFBIG from a file size limit) stops the run at once with a
  DiskFullError naming the file and the free bytes (synthgen.dataset.disk_full); the partial
  shard is removed and the manifest stays the last whole one (written atomically); the same
  command resumes.
- A renderer process that dies (a segfault, an out-of-memory kill) breaks the pool: a new one
  is started (synthgen.dataset.render_pool). A shard that fails MAX_TRIES times is named in
  the final error, the others are completed.

tests/test_faults.py lands each fault at an exact point of a shard through the ShardHooks
that `run_render` passes to every renderer process.
"""

from __future__ import annotations

import dataclasses
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from synthgen.core.files import TEMP_GLOB
from synthgen.core.folder_lock import FolderLock, FolderLockedError
from synthgen.core.processes import sigterm_as_interrupt, stop_pool
from synthgen.dataset.disk_full import DiskFullError, disk_full_as_error, write_json_or_disk_full
from synthgen.dataset.manifest import (
    key_to_shard_path,
    manifest_path,
    read_manifest,
    scene_manifest,
    shard_name,
    shard_record,
    shard_relpath,
    write_key_to_shard,
)
from synthgen.dataset.sample_maker import sample_key
from synthgen.dataset.shard_task import (
    MAX_TRIES,
    NON_RETRYABLE,
    RendererDied,
    RenderJob,
    ShardHooks,
    ShardResult,
    ShardTask,
)
from synthgen.scene.config import SceneConfig, config_hash

__all__ = ["RenderSummary", "plan_shards", "run_render"]


class _StopRun(Exception):
    """A shard failed with a NON_RETRYABLE error: stop the run (the error is in summary.failed)."""


@dataclass
class RenderSummary:
    """What a run did; printed at the end and returned to callers."""

    images: int = 0
    shards: int = 0
    skipped_shards: int = 0
    seconds: float = 0.0
    skipped_backgrounds: int = 0
    retries: int = 0
    failed: list[str] = dataclasses.field(default_factory=list)
    verified_shards: int = 0  # found whole on disk but not booked (a killed run's last shards), booked now

    def line(self) -> str:
        rate = self.images / self.seconds if self.seconds else 0.0
        verified = f", {self.verified_shards} found whole on disk and booked" if self.verified_shards else ""
        return (
            f"{self.images} images in {self.shards} shards ({self.skipped_shards} already done{verified}), "
            f"{self.seconds:.1f} s, {rate:.2f} images/s, {self.skipped_backgrounds} skipped backgrounds, "
            f"{self.retries} retries" + (f", FAILED: {', '.join(self.failed)}" if self.failed else "")
        )


def plan_shards(images: int, shard_size: int, splits: tuple[tuple[str, float], ...]) -> list[ShardTask]:
    """Cut N images into shards and assign whole shards to splits (in order of the splits)."""
    n_shards = math.ceil(images / shard_size)
    if not splits:
        assignment = [("", s) for s in range(n_shards)]
    else:
        assignment, start = [], 0
        for i, (name, fraction) in enumerate(splits):
            count = n_shards - start if i == len(splits) - 1 else round(fraction * n_shards)
            assignment += [(name, s) for s in range(start, start + count)]
            start += count
    tasks, local = [], {}
    for split, shard in assignment:
        k = local.get(split, 0)
        local[split] = k + 1
        first = shard * shard_size
        tasks.append(ShardTask(shard, split, shard_name(k), min(shard_size, images - first), first))
    return tasks


def run_render(
    config: SceneConfig,
    out_dir: str | Path,
    workers: int = 1,
    progress: bool = True,
    ray_address: str | None = None,
    hooks: ShardHooks | None = None,
) -> RenderSummary:
    """Render the dataset of `config` into `out_dir`, resuming whatever is already complete.

    Args:
        workers: renderer processes (local), or concurrent tasks on Ray (0 = all CPUs).
        ray_address: run the shard tasks on this Ray cluster ("auto", "ray://host:port",
            or "local" to start one on this machine) instead of local processes.
        hooks: called by every renderer process at fixed points of each shard
            (synthgen.dataset.shard_task.ShardHooks; tests inject faults with it); None: none.

    Raises:
        RuntimeError: another run holds the folder, or the folder holds a dataset of a
            different config, or shards failed after MAX_TRIES attempts, or a shard failed
            with a NON_RETRYABLE error (the run stops at once, naming the class), or no Ray
            cluster answers at ray_address (checked before anything is written).
        KeyboardInterrupt: Ctrl-C or SIGTERM, after the worker processes are ended and the
            complete shards are booked (manifest state "incomplete"); the same call resumes.
    """
    job = RenderJob(config, Path(out_dir), workers, progress, ray_address, hooks or ShardHooks())
    if ray_address:
        from synthgen.dataset.ray_backend import ray_init

        ray_init(ray_address)
    with sigterm_as_interrupt():
        return _render(job)


@dataclass
class _Plan:
    """A run's shards: all of them, the ones still to render, the manifest booking the others."""

    tasks: list[ShardTask]
    todo: list[ShardTask]
    manifest: dict[str, Any]
    summary: RenderSummary

    @property
    def done(self) -> dict[str, Any]:
        """relpath -> manifest record of every booked shard."""
        return self.manifest["shards"]


@dataclass
class _Stop:
    """Why the shard tasks stopped before all were booked (all unset: they did not)."""

    interrupted: bool = False  # Ctrl-C or SIGTERM
    stopped: bool = False  # a NON_RETRYABLE error
    disk_full: DiskFullError | None = None

    def __bool__(self) -> bool:
        return self.interrupted or self.stopped or self.disk_full is not None


def _render(job: RenderJob) -> RenderSummary:
    """The run's steps: probes, lock, resume plan, renderers, results, final manifest, outcome."""
    if job.config.render.renderer == "mitsuba" and not job.ray_address:
        from synthgen.render.mitsuba_variants import start_variant_probes

        start_variant_probes()  # the workers start meanwhile and take the verdicts once settled (render_pool)
    job.out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    with _render_lock(job.out):
        plan = _plan_resume(job)
        stop = _render_todo(job, plan)
        _write_final_manifest(job, plan, stop)
    plan.summary.seconds = time.time() - start
    _raise_for_stop(plan, stop)
    return plan.summary


def _render_lock(out: Path) -> FolderLock:
    """The folder's lock, taken (not waited for).

    Raises:
        RuntimeError: another run holds it, naming the holder and the way out.
    """
    try:
        return FolderLock(out).acquire()
    except FolderLockedError as exc:
        raise RuntimeError(
            f"{out}: another synthgen render is writing here ({exc.holder}); "
            "wait for it to finish or choose another --out"
        ) from None


def _plan_resume(job: RenderJob) -> _Plan:
    """The shards to render: those the manifest does not book with a matching file, less those found whole.

    Also removes every temporary file (the lock is held: they are a dead run's).

    Raises:
        RuntimeError: the folder's manifest is of another config.
    """
    from synthgen.dataset.shards import sha256_file

    config, out = job.config, job.out
    tasks = plan_shards(config.output.images, config.output.shard_size, config.output.splits)
    resuming = manifest_path(out).exists()
    manifest = _resumed_manifest(out, config) if resuming else _new_manifest(config)
    for stale in out.rglob(TEMP_GLOB):  # we hold the lock: any temporary file is a dead run's
        stale.unlink()
    plan = _Plan(tasks, [], manifest, RenderSummary())
    for task in tasks:
        rel = shard_relpath(task.split, task.name)
        record = plan.done.get(rel)
        if record and (out / rel).exists() and sha256_file(out / rel) == record["sha256"]:
            plan.summary.skipped_shards += 1
            continue
        plan.done.pop(rel, None)
        # A shard file the manifest does not book: a killed run renamed it and died before booking
        # it. Booked only once read back whole, and only into this config's own manifest (the
        # manifest is written before any shard); anything else is rendered again and replaced.
        verified = _verified_shard(out, task) if resuming and record is None else None
        if verified is not None:
            plan.done[rel] = verified
            plan.summary.verified_shards += 1
            continue
        plan.todo.append(task)
    return plan


def _resumed_manifest(out: Path, config: SceneConfig) -> dict[str, Any]:
    """The folder's manifest, which must be of `config`.

    Raises:
        RuntimeError: it is another config's, naming both hashes and the way out.
    """
    digest = config_hash(config)
    manifest = read_manifest(out)
    if manifest.get("config_hash") != digest:
        theirs = str(manifest.get("config_hash", "?"))[:12]
        raise RuntimeError(
            f"{manifest_path(out)}: holds a dataset of another config (hash {theirs}, this one "
            f"{digest[:12]}); render into a new --out or delete the folder"
        )
    return manifest


def _new_manifest(config: SceneConfig) -> dict[str, Any]:
    """The manifest of a new dataset of `config`, booking no shard yet."""
    return scene_manifest(config, {}, "running")


def _verified_shard(out: Path, task: ShardTask) -> dict[str, Any] | None:
    """The manifest record of `task`'s shard file, if it reads back whole with exactly its samples; else None.

    For a shard a killed run renamed into place but did not book: every sample must decode
    and the keys must be the shard's own, in order.
    """
    from synthgen.dataset.shards import ShardError, ShardRecord, decode_sample, iter_shard, sha256_file

    path = out / shard_relpath(task.split, task.name)
    if not path.is_file():
        return None
    keys = []
    try:
        for key, members in iter_shard(path):
            decode_sample(members, source=f"{path}:{key}", key=key)
            keys.append(key)
        digest, size = sha256_file(path), path.stat().st_size
    except (ShardError, OSError, ValueError):
        return None
    if keys != [sample_key(task.shard, j) for j in range(task.samples)]:
        return None
    return shard_record(ShardRecord(task.name, len(keys), size, digest), task.shard, task.split, keys)


def _render_todo(job: RenderJob, plan: _Plan) -> _Stop:
    """Start the renderers, write the folder's models and manifest, run the shard tasks; why they stopped."""
    from synthgen.dataset.render_pool import send_verdicts, start_pool
    from synthgen.render.mitsuba_variants import settle_variant_probes

    # The renderer processes start now and build their samplers (and, but for Mitsuba's
    # probe verdicts, their renderers) while this process writes the models folder and
    # the manifest; no shard task is submitted before the manifest is on disk.
    first_workers = min(job.workers, len(plan.todo))
    pool, waiting = (None, None) if job.ray_address or not plan.todo else start_pool(job, first_workers)
    try:
        _write_folder(job, plan)
        if waiting is not None:
            send_verdicts(waiting, settle_variant_probes(), first_workers)  # one per process of the pool
    except BaseException:
        if pool is not None:
            stop_pool(pool)
        raise
    return _run_tasks(job, plan, pool)


def _write_folder(job: RenderJob, plan: _Plan) -> None:
    """The split folders, the BOP models folder (once) and the manifest, state "running"."""
    from synthgen.assets.registry import load_registry
    from synthgen.dataset.bop_io import write_models_folder

    out, config = job.out, job.config
    for split in {t.split for t in plan.tasks}:
        (out / split).mkdir(parents=True, exist_ok=True)
    if not (out / "models" / "models_info.json").exists():
        with disk_full_as_error(out / "models"):
            write_models_folder(out, load_registry(config.objects.asset_dirs), list(config.objects.classes))
    plan.manifest["state"] = "running"
    write_json_or_disk_full(manifest_path(out), plan.manifest)


def _run_tasks(job: RenderJob, plan: _Plan, pool: ProcessPoolExecutor | None) -> _Stop:
    """Run the plan's shard tasks on `pool` (or Ray), booking each; why they stopped early, if they did.

    A stopped run's renderer processes are ended by now, so its partial shards are removed.
    """
    booking = _Booking(job, plan)
    stop = _Stop()
    try:
        if job.ray_address:
            from synthgen.dataset.ray_backend import run_on_ray

            run_on_ray(job, plan.todo, booking)
        else:
            from synthgen.dataset.render_pool import run_on_pool

            run_on_pool(pool, job, plan.todo, booking)
    except KeyboardInterrupt:
        stop.interrupted = True
    except _StopRun:
        stop.stopped = True
    except DiskFullError as exc:
        stop.disk_full = exc
    finally:
        booking.close()
    if stop and not job.ray_address:  # our workers are ended: partial shards go
        for stale in job.out.rglob(TEMP_GLOB):
            stale.unlink(missing_ok=True)
    return stop


class _Booking:
    """Books finished shard tasks: into the manifest (rewritten after each shard), the summary and the bar."""

    def __init__(self, job: RenderJob, plan: _Plan):
        self.out, self.plan, self.summary = job.out, plan, plan.summary
        self.tries: dict[int, int] = {}
        self.bar = None
        if job.progress:
            from tqdm import tqdm

            total, todo = sum(t.samples for t in plan.tasks), sum(t.samples for t in plan.todo)
            self.bar = tqdm(
                total=total, initial=total - todo, unit="img", desc=f"render {self.out.name}", dynamic_ncols=True
            )

    def book(self, task: ShardTask, result: ShardResult | BaseException) -> bool:
        """Book one finished task; False when it failed and should run again.

        Raises:
            DiskFullError: the result is one (it recurs until space is freed: the run stops now).
            _StopRun: the result is a NON_RETRYABLE error (named in summary.failed).
        """
        rel = shard_relpath(task.split, task.name)
        if isinstance(result, DiskFullError):
            raise result
        if isinstance(result, NON_RETRYABLE):
            self.summary.failed.append(f"{rel}: {type(result).__name__}: {result} (not retried: it recurs)")
            raise _StopRun
        if isinstance(result, BaseException):
            self.tries[task.shard] = self.tries.get(task.shard, 0) + 1
            if self.tries[task.shard] < MAX_TRIES:
                self.summary.retries += 1
                return False
            why = str(result) if isinstance(result, RendererDied) else f"{type(result).__name__}: {result}"
            self.summary.failed.append(f"{rel}: {why}")
            return True
        self.plan.done[rel] = shard_record(result.record, result.task.shard, result.task.split, result.keys)
        self.plan.manifest["render_info"] = result.render_info
        write_json_or_disk_full(manifest_path(self.out), self.plan.manifest)
        self.summary.images += result.task.samples
        self.summary.shards += 1
        self.summary.skipped_backgrounds += result.skipped_backgrounds
        if self.bar is not None:
            self.bar.update(result.task.samples)
        return True

    def count_unblamed_retry(self) -> None:
        """A renderer process died outside any shard; the shards in flight run again."""
        self.summary.retries += 1

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _write_final_manifest(job: RenderJob, plan: _Plan, stop: _Stop) -> None:
    """key_to_shard.json per split and the manifest, state "complete" or "incomplete".

    Raises:
        DiskFullError: a full disk, unless the run already stopped for one (then the manifest
            on disk stays the last whole one; a shard it does not book yet is read back and
            booked by the next run).
    """
    plan.manifest["state"] = "complete" if len(plan.done) == len(plan.tasks) else "incomplete"
    try:
        for split in {t.split for t in plan.tasks}:
            with disk_full_as_error(key_to_shard_path(job.out, split)):
                write_key_to_shard(job.out, split, plan.done)
        write_json_or_disk_full(manifest_path(job.out), plan.manifest)
    except DiskFullError:
        if stop.disk_full is None:
            raise


def _raise_for_stop(plan: _Plan, stop: _Stop) -> None:
    """The error a run that did not complete ends with (none for a complete one)."""
    summary = plan.summary
    if stop.disk_full is not None:
        raise stop.disk_full
    if stop.interrupted:
        raise KeyboardInterrupt(
            f"stopped: {len(plan.done)} of {len(plan.tasks)} shards complete; rerun the same command to resume"
        )
    if stop.stopped:
        raise RuntimeError(f"render stopped: {'; '.join(summary.failed)}")
    if summary.failed:
        raise RuntimeError(
            f"{len(summary.failed)} shard(s) failed after {MAX_TRIES} tries: "
            + "; ".join(summary.failed)
            + "; the other shards are complete: rerun the same command to retry these"
        )
