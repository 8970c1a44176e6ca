"""`synthgen render`: shard tasks, a pool of renderer processes, atomic shards, resume.

Images are numbered 0..N-1 and cut into shards of `shard_size`; shard s holds images
s*K .. s*K+K-1, and sample j of shard s is drawn from (seed, s, j), so a shard is an
independent unit of work whose content does not depend on which worker renders it or
how many workers there are. Splits take whole shards (the first ones go to the first
split). Each worker process owns one renderer (Blender's Python is not thread-safe).

A shard is written under a temporary name and renamed when complete; the manifest
(dataset.json) records it with its sha256 only after that. A killed run leaves
temporary files, which the next identical command removes before it renders the
missing shards, and at most a shard per renderer renamed but not booked (Faults, below).
A lock file refuses a second concurrent run into the same folder.
A failed shard is retried (MAX_TRIES in all), except for errors that would recur on
every try (NON_RETRYABLE: a class mesh that cannot be collision-tested), which stop the
run at once.

Stopping: SIGTERM (`kill`, a batch scheduler, a container stop) stops a run as Ctrl-C does:
the driver ends its renderer processes, books the complete shards, removes the partial
ones and marks the manifest "incomplete"; the same command resumes. A renderer process
also dies with the driver when the driver is killed outright (SIGKILL, an out-of-memory
kill: `exit_with_parent`), so no run leaves renderers behind.

Faults (docs: "what happens when ..."):
- A run killed outright (SIGKILL, a power cut) leaves temporary files, which the next run
  removes, and perhaps a shard renamed into place that the manifest does not book yet. The
  next run books such a shard only after reading it back whole (every sample decodes, the
  keys are exactly the shard's) and only when it resumes this config's manifest; any other
  shard file is rendered again and replaced. So no sample is lost or written twice.
- A full disk (ENOSPC, EDQUOT, or EFBIG from a file size limit) stops the run at once with a
  DiskFullError naming the file and the free bytes; the partial shard is removed and the
  manifest stays the last whole one (written atomically); the same command resumes.
- A renderer process that dies (a segfault, an out-of-memory kill) breaks the pool: a new one
  is started. The shard the dead process was writing (found by the process id in its
  temporary file name) counts a try; the other shards in flight run again without one.
  A shard that fails MAX_TRIES times is named in the final error, the others are completed.

Test hook: the environment variable SYNTHGEN_FAULT=ACTION:POINT:WHEN makes a renderer
process fail at an exact point, for tests/test_faults.py; it is read once per process
(`_worker_init`) and costs a dict lookup per sample when unset. ACTION is "kill" (SIGKILL
the driver and this process: a run killed outright), "die" (SIGKILL this renderer process
only) or "exit" (os._exit(70) of this renderer process). POINT is "render" (before a
sample is rendered: the shard's temporary file holds the earlier samples), "write" (all
samples added, before the shard is finished, fsynced and renamed) or "rename" (right after
the rename, before the driver books the shard). WHEN is N (the Nth time this process
reaches POINT) or sS (every time it reaches POINT in global shard S).
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import fcntl
import hashlib
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from synthgen.assets.measure import CollisionMeshError
from synthgen.core.files import TEMP_GLOB, write_json_atomic
from synthgen.core.memory import keep_freed_pages
from synthgen.dataset.manifest import (
    key_to_shard_path,
    manifest_path,
    new_manifest,
    read_manifest,
    shard_name,
    shard_record,
    shard_relpath,
    write_key_to_shard,
)
from synthgen.scene.config import SceneConfig

__all__ = [
    "DISK_FULL_ERRNOS",
    "FAULT_ENV",
    "MAX_TRIES",
    "NON_RETRYABLE",
    "DiskFullError",
    "RenderSummary",
    "ShardTask",
    "config_hash",
    "disk_full_error",
    "exit_with_parent",
    "plan_shards",
    "render_sample",
    "run_render",
    "sample_key",
    "sigterm_as_interrupt",
    "software_versions",
]

MAX_TRIES = 3
NON_RETRYABLE: tuple[type[BaseException], ...] = (CollisionMeshError,)  # they recur: the run stops at once


DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)  # EFBIG: a file size limit (ulimit -f)
FAULT_ENV = "SYNTHGEN_FAULT"  # the test hook (module docstring)


class _StopRun(Exception):
    """A shard failed with a NON_RETRYABLE error: stop the run (the error is in summary.failed)."""


class DiskFullError(RuntimeError):
    """No space (or a file size limit) while writing a file of the run; the same command resumes."""


class _RendererDied(RuntimeError):
    """The renderer process writing a shard died (the driver's record of it, for summary.failed)."""


def disk_full_error(path: str | Path, exc: OSError) -> DiskFullError:
    """The DiskFullError for an OSError of DISK_FULL_ERRNOS while writing `path`: the file, free bytes, the way out."""
    path = Path(path)
    try:
        stat = os.statvfs(path.parent)
        free = f"{stat.f_bavail * stat.f_frsize} bytes free"
    except OSError:
        free = "free space unknown"
    why = "a file size limit (ulimit -f) reached" if exc.errno == errno.EFBIG else exc.strerror or "no space"
    return DiskFullError(f"disk full writing {path}: {free} ({why}); free space and rerun the same command to resume")


@contextmanager
def _disk_full_as_error(path: str | Path) -> Iterator[None]:
    """Within the block an OSError of DISK_FULL_ERRNOS becomes the DiskFullError naming `path`."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in DISK_FULL_ERRNOS:
            raise
        raise disk_full_error(path, exc) from None


def _write_json(path: Path, data: Any) -> None:
    """write_json_atomic (the old file stays whole on failure), a full disk raised as DiskFullError."""
    with _disk_full_as_error(path):
        write_json_atomic(path, data)


@dataclass(frozen=True)
class ShardTask:
    """One shard to render: global index (seeds), split and file name, sample count."""

    shard: int
    split: str
    name: str
    samples: int
    first_image: int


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


# Fields added after datasets were first recorded, each with the value that renders what
# the code did before it existed: at that value the field is left out of the record, so
# the manifests written before it still match their config_hash and rebuild the same.
_LATER_FIELDS = {("pose", "z_far"): "per_class"}


def recorded_config(config: SceneConfig) -> dict:
    """The resolved config as a manifest records it ("config"), and as config_hash hashes it."""
    data = dataclasses.asdict(config)
    for (section, field), legacy in _LATER_FIELDS.items():
        if data[section].get(field) == legacy:
            del data[section][field]
    return data


def config_hash(config: SceneConfig) -> str:
    """sha256 of the resolved config: what decides every pixel and annotation."""
    return hashlib.sha256(json.dumps(recorded_config(config), sort_keys=True).encode()).hexdigest()


# ----------------------------------------------------------------------------- processes

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def exit_with_parent() -> None:
    """Have the kernel SIGKILL this child process when its parent dies (Linux; elsewhere a no-op).

    Call it first thing in a worker process (a renderer, a DataLoader worker). A parent that
    stops cleanly ends its workers itself; this covers a parent killed outright (SIGKILL, an
    out-of-memory kill), which would otherwise leave its workers running as orphans. The
    parent is the thread that started the worker, so start workers from a thread that
    outlives them (the main thread).
    """
    parent = multiprocessing.parent_process()
    if not sys.platform.startswith("linux") or parent is None:
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        return  # not fatal: the parent still ends its workers when it stops cleanly
    if os.getppid() != parent.pid:  # the parent died before the prctl call took effect
        os._exit(1)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM raises KeyboardInterrupt like Ctrl-C (main thread only; restored after)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _stop_pool(pool: ProcessPoolExecutor, grace_s: float = 5.0) -> None:
    """End a pool's worker processes now (SIGTERM, then SIGKILL after grace_s) and drop its queued tasks.

    Their unfinished shards are only temporary files, removed by the next run.
    """
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for process in processes:
        process.terminate()
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.kill()
            process.join()
    pool.shutdown(wait=False, cancel_futures=True)


# ----------------------------------------------------------------------------- workers

_WORKER: dict[str, Any] = {}


_VERDICT_WAIT_S = 600.0  # seconds a worker waits for the driver's Mitsuba probe verdicts


def _worker_init(config: SceneConfig, verdicts: Any = None) -> None:
    """Build this process's sampler and its one renderer (kept for every later shard).

    Args:
        verdicts: for a pool started while the driver's Mitsuba variant probes still run, a
            queue that brings their verdicts ($SYNTHGEN_MITSUBA_PROBED) once settled: the
            sampler is built meanwhile, the renderer after them, so this process does not
            probe again. None: the verdicts, if any, are in the inherited environment.
    """
    from synthgen.render.factory import make_renderer
    from synthgen.scene.sampler import SceneSampler

    digest = config_hash(config)
    if _WORKER.get("config_hash") == digest:
        return
    if multiprocessing.parent_process() is not None:
        exit_with_parent()
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle
    keep_freed_pages()  # a renderer process: its per-image arrays reuse their pages (core.memory)
    if "renderer" in _WORKER:
        _WORKER.pop("renderer").close()
    _WORKER["sampler"] = SceneSampler(config)
    if verdicts is not None:
        import queue

        from synthgen.render.mitsuba import PROBED_ENV

        try:
            os.environ[PROBED_ENV] = verdicts.get(timeout=_VERDICT_WAIT_S)
        except queue.Empty:
            raise RuntimeError(f"no Mitsuba variant verdicts from the driver in {_VERDICT_WAIT_S:.0f} s") from None
    _WORKER["renderer"] = make_renderer(config.render.renderer)
    _WORKER["output"] = config.output
    _WORKER["config_hash"] = digest
    _WORKER["fault"] = _parse_fault(os.environ.get(FAULT_ENV, ""))
    _WORKER["fault_hits"] = 0


_FAULT_ACTIONS, _FAULT_POINTS = ("kill", "die", "exit"), ("render", "write", "rename")


def _parse_fault(spec: str) -> tuple[str, str, int | None, int | None] | None:
    """SYNTHGEN_FAULT "ACTION:POINT:WHEN" as (action, point, nth, shard); None when unset.

    Raises:
        ValueError: naming the variable, for a malformed value.
    """
    if not spec:
        return None
    action, _, rest = spec.partition(":")
    point, _, when = rest.partition(":")
    nth = int(when) if when.isdigit() and int(when) > 0 else None
    shard = int(when[1:]) if when[:1] == "s" and when[1:].isdigit() else None
    if action not in _FAULT_ACTIONS or point not in _FAULT_POINTS or (nth is None and shard is None):
        raise ValueError(
            f"{FAULT_ENV}={spec!r}: expected ACTION:POINT:WHEN with ACTION one of {_FAULT_ACTIONS}, "
            f"POINT one of {_FAULT_POINTS}, WHEN N (the Nth time) or sS (in shard S), e.g. kill:rename:2"
        )
    return action, point, nth, shard


def _fault_point(point: str, shard: int) -> None:
    """The test hook (module docstring): fail here when SYNTHGEN_FAULT names this point."""
    fault = _WORKER.get("fault")
    if fault is None or fault[1] != point:
        return
    action, _, nth, at_shard = fault
    if nth is not None:
        _WORKER["fault_hits"] += 1
        if _WORKER["fault_hits"] != nth:
            return
    elif shard != at_shard:
        return
    if action == "exit":
        os._exit(70)
    parent = multiprocessing.parent_process()
    if action == "kill" and parent is not None:
        os.kill(parent.pid, signal.SIGKILL)
    os.kill(os.getpid(), signal.SIGKILL)


def _render_shard_in(config: SceneConfig, task: ShardTask, out_dir: str):
    """A shard task for Ray: the worker process keeps its renderer between tasks."""
    _worker_init(config)
    return _render_shard(task, out_dir)


def sample_key(shard: int, index: int) -> str:
    """The key of sample `index` of global shard `shard`: "SSSSSS_IIIIII" (docs/architecture.md, "Dataset on disk")."""
    return f"{shard:06d}_{index:06d}"


def render_sample(
    sampler: Any, renderer: Any, output: Any, shard: int, index: int
) -> tuple[str, dict[str, bytes], Any]:
    """Draw, render, finish and encode sample `index` of global shard `shard`: the one per-sample path.

    `synthgen render` (each shard task) and the trainer's online generation
    (synthgen.dataset.online) both call this, so an online sample is the sample a render of
    the same scene, seed and key writes into its shard (to the renderer's float rounding).

    Args:
        sampler: the scene's synthgen.scene.sampler.SceneSampler.
        renderer: this process's renderer (synthgen.render.factory.make_renderer).
        output: the scene's OutputConfig (image format, JPEG quality, depth).
        shard, index: the seed path (seed, shard, index) of the sample.

    Returns:
        (key, {"KEY.rgb.png": bytes, ...} from synthgen.dataset.shards.sample_members, the Sample).
    """
    from synthgen.dataset.shards import sample_members
    from synthgen.finish.produce import produce_sample

    spec = sampler.sample(shard, index)
    sample = produce_sample(spec, renderer, sampler.backgrounds, sampler.poses.geometries)
    key = sample_key(shard, index)
    return key, sample_members(key, sample, output.image_format, output.jpeg_quality, output.depth), sample


def _render_shard(task: ShardTask, out_dir: str) -> tuple[ShardTask, Any, list[str], int, dict]:
    from synthgen.dataset.shards import ShardWriter

    sampler, renderer, output = _WORKER["sampler"], _WORKER["renderer"], _WORKER["output"]
    folder = Path(out_dir) / task.split if task.split else Path(out_dir)
    keys, skipped, info = [], 0, {}
    with _disk_full_as_error(folder / task.name), ShardWriter(folder / task.name) as writer:
        for j in range(task.samples):
            _fault_point("render", task.shard)
            key, members, sample = render_sample(sampler, renderer, output, task.shard, j)
            writer.add(key, members)
            keys.append(key)
            skipped += int(sample.background_skipped)
            info = sample.render_info
        _fault_point("write", task.shard)
        record = writer.close()
    _fault_point("rename", task.shard)
    return task, record, keys, skipped, info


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


def _exit_reason(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


def _crashed_shards(out: Path, processes: dict[int, Any], in_flight: list[ShardTask]) -> dict[ShardTask, str]:
    """The shards in flight whose renderer process died on its own, with how it died.

    After a pool breaks, ProcessPoolExecutor SIGTERMs its other processes; the one that died
    first has another exit code. Its shard is the one whose temporary file carries its pid
    (synthgen.core.files.temp_path: .NAME.tmp-PID-TOKEN). Empty when no shard is known (a
    process died between shards, or was itself ended by SIGTERM).
    """
    dead = {
        pid: _exit_reason(p.exitcode) for pid, p in processes.items() if p.exitcode not in (None, 0, -signal.SIGTERM)
    }
    by_file = {(t.split, t.name): t for t in in_flight}
    found: dict[ShardTask, str] = {}
    for tmp in out.rglob(TEMP_GLOB):
        name, _, owner = tmp.name[1:].partition(".tmp-")
        pid = owner.split("-", 1)[0]
        split = "" if tmp.parent == out else tmp.parent.relative_to(out).as_posix()
        task = by_file.get((split, name))
        if task is not None and pid.isdigit() and int(pid) in dead:
            found[task] = dead[int(pid)]
    return found


# ----------------------------------------------------------------------------- driver


def _ray_init(address: str) -> None:
    """Connect this driver to the Ray cluster at `address` ("local": start one on this machine).

    Raises:
        RuntimeError: no cluster answers at `address` (one line, naming both ways out:
            `--ray local`, or `ray start --head` then `--ray auto`).
    """
    import ray

    try:
        ray.init(address=None if address == "local" else address, ignore_reinit_error=True, log_to_driver=False)
    except ConnectionError as exc:
        if address == "local":
            raise
        # Ray's own text points at its `--address` flag; keep only what it found, then our options.
        found = " ".join(str(exc).split()).split(". Please")[0].rstrip(".") or type(exc).__name__
        where = "no running Ray cluster found" if address == "auto" else f"cannot connect to a Ray cluster at {address}"
        raise RuntimeError(
            f"--ray {address}: {where} ({found}); use --ray local to start a local cluster here, "
            "or start one with `ray start --head` and rerun with --ray auto"
        ) from None


def _ray_results(address: str, config: SceneConfig, tasks: list[ShardTask], out_dir: str, workers: int):
    """Run shard tasks on a Ray cluster; yield (task, result or exception) as they finish.

    Every node must see `out_dir` at the same path (a shared filesystem) and have
    synthgen installed. Ray retries a task whose worker process died (max_retries=2).
    """
    import ray

    _ray_init(address)
    remote = ray.remote(num_cpus=1, max_retries=2)(_render_shard_in)
    limit = workers if workers > 0 else max(1, int(ray.cluster_resources().get("CPU", 1)))
    queue, running = list(tasks), {}
    while queue or running:
        while queue and len(running) < limit:
            task = queue.pop(0)
            running[remote.remote(config, task, out_dir)] = task
        ready, _ = ray.wait(list(running), num_returns=1)
        task = running.pop(ready[0])
        try:
            yield task, ray.get(ready[0])
        except Exception as exc:
            yield task, exc


class _Lock:
    """An exclusive lock on DIR/.synthgen.lock, refused (not waited for) when held."""

    def __init__(self, out_dir: Path):
        self.path = out_dir / ".synthgen.lock"

    def __enter__(self) -> _Lock:
        self.fh = open(self.path, "a+")
        try:
            fcntl.flock(self.fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.fh.seek(0)
            holder = self.fh.read().strip() or "another process"
            self.fh.close()
            raise RuntimeError(
                f"{self.path.parent}: another synthgen render is writing here ({holder}); "
                "wait for it to finish or choose another --out"
            ) from None
        self.fh.seek(0)
        self.fh.truncate()
        self.fh.write(f"pid {os.getpid()}")
        self.fh.flush()
        return self

    def __exit__(self, *exc) -> None:
        fcntl.flock(self.fh, fcntl.LOCK_UN)
        self.fh.close()


def software_versions(renderer: str) -> dict[str, str]:
    """The versions a manifest records: synthgen, bpy, mitsuba, numpy and the renderer used."""
    from importlib.metadata import PackageNotFoundError, version

    import synthgen

    out = {"synthgen": synthgen.__version__}
    for package in ("bpy", "mitsuba", "numpy"):
        try:
            out[package] = version(package)
        except PackageNotFoundError:
            out[package] = "not installed"
    out["renderer"] = renderer
    return out


def run_render(
    config: SceneConfig, out_dir: str | Path, workers: int = 1, progress: bool = True, ray_address: str | None = None
) -> RenderSummary:
    """Render the dataset of `config` into `out_dir`, resuming whatever is already complete.

    Args:
        workers: renderer processes (local), or concurrent tasks on Ray (0 = all CPUs).
        ray_address: run the shard tasks on this Ray cluster ("auto", "ray://host:port",
            or "local" to start one on this machine) instead of local processes.

    Raises:
        RuntimeError: another run holds the folder, or the folder holds a dataset of a
            different config, or shards failed after MAX_TRIES attempts, or a shard failed
            with a NON_RETRYABLE error (the run stops at once, naming the class), or no Ray
            cluster answers at ray_address (checked before anything is written).
        KeyboardInterrupt: Ctrl-C or SIGTERM, after the worker processes are ended and the
            complete shards are booked (manifest state "incomplete"); the same call resumes.
    """
    if ray_address:
        _ray_init(ray_address)
    with sigterm_as_interrupt():
        return _run_render(config, Path(out_dir), workers, progress, ray_address)


def _run_render(config: SceneConfig, out: Path, workers: int, progress: bool, ray_address: str | None) -> RenderSummary:
    from synthgen.dataset.bop_io import write_models_folder
    from synthgen.dataset.shards import sha256_file

    _parse_fault(os.environ.get(FAULT_ENV, ""))  # a malformed test hook fails here, not in every renderer
    if config.render.renderer == "mitsuba" and not ray_address:
        from synthgen.render.mitsuba import start_variant_probes

        start_variant_probes()  # the workers start meanwhile and take the verdicts once settled (_start_pool)
    out.mkdir(parents=True, exist_ok=True)
    summary = RenderSummary()
    start = time.time()
    with _Lock(out):
        digest = config_hash(config)
        tasks = plan_shards(config.output.images, config.output.shard_size, config.output.splits)
        resuming = manifest_path(out).exists()
        if resuming:
            manifest = read_manifest(out)
            if manifest.get("config_hash") != digest:
                theirs = str(manifest.get("config_hash", "?"))[:12]
                raise RuntimeError(
                    f"{manifest_path(out)}: holds a dataset of another config (hash {theirs}, this one "
                    f"{digest[:12]}); render into a new --out or delete the folder"
                )
        else:
            manifest = new_manifest(
                {
                    "config": recorded_config(config),
                    "config_hash": digest,
                    "seed": config.seed,
                    "versions": software_versions(config.render.renderer),
                    "classes": list(config.objects.classes),
                    "images": config.output.images,
                    "shards": {},
                    "state": "running",
                }
            )
        for stale in out.rglob(TEMP_GLOB):  # we hold the lock: any temporary file is a dead run's
            stale.unlink()
        done = manifest["shards"]
        todo = []
        for task in tasks:
            rel = shard_relpath(task.split, task.name)
            record = done.get(rel)
            if record and (out / rel).exists() and sha256_file(out / rel) == record["sha256"]:
                summary.skipped_shards += 1
                continue
            done.pop(rel, None)
            # A shard file the manifest does not book: a killed run renamed it and died before booking
            # it. Booked only once read back whole, and only into this config's own manifest (the
            # manifest is written before any shard); anything else is rendered again and replaced.
            verified = _verified_shard(out, task) if resuming and record is None else None
            if verified is not None:
                done[rel] = verified
                summary.verified_shards += 1
                continue
            todo.append(task)
        # The renderer processes start now and build their samplers (and, but for Mitsuba's
        # probe verdicts, their renderers) while this process writes the models folder and
        # the manifest; no shard task is submitted before the manifest is on disk.
        first_workers = min(workers, len(todo))
        pool, verdicts = (None, None) if ray_address or not todo else _start_pool(config, first_workers)
        try:
            for split in {t.split for t in tasks}:
                (out / split).mkdir(parents=True, exist_ok=True)
            if not (out / "models" / "models_info.json").exists():
                from synthgen.assets.registry import load_registry

                with _disk_full_as_error(out / "models"):
                    write_models_folder(out, load_registry(config.objects.asset_dirs), list(config.objects.classes))
            manifest["state"] = "running"
            _write_json(manifest_path(out), manifest)
            if verdicts is not None:
                _send_verdicts(verdicts, first_workers)  # one per process of the pool
        except BaseException:
            if pool is not None:
                _stop_pool(pool)
            raise
        tries: dict[int, int] = {}
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=sum(t.samples for t in tasks), initial=sum(t.samples for t in tasks) - sum(
                t.samples for t in todo), unit="img", desc=f"render {out.name}", dynamic_ncols=True)  # fmt: skip
        interrupted = stopped = False
        disk_full: DiskFullError | None = None

        def record_result(task: ShardTask, result: Any) -> bool:
            """Book one finished task; False when it failed and should run again."""
            rel = shard_relpath(task.split, task.name)
            if isinstance(result, DiskFullError):
                raise result  # it recurs until space is freed: stop now
            if isinstance(result, NON_RETRYABLE):
                summary.failed.append(f"{rel}: {type(result).__name__}: {result} (not retried: it recurs)")
                raise _StopRun
            if isinstance(result, BaseException):
                tries[task.shard] = tries.get(task.shard, 0) + 1
                if tries[task.shard] < MAX_TRIES:
                    summary.retries += 1
                    return False
                why = str(result) if isinstance(result, _RendererDied) else f"{type(result).__name__}: {result}"
                summary.failed.append(f"{rel}: {why}")
                return True
            task, record, keys, skipped, info = result
            done[rel] = shard_record(record, task.shard, task.split, keys)
            manifest["render_info"] = info
            _write_json(manifest_path(out), manifest)
            summary.images += task.samples
            summary.shards += 1
            summary.skipped_backgrounds += skipped
            if bar is not None:
                bar.update(task.samples)
            return True

        unknown_deaths = 0  # pool breaks that no shard could be blamed for
        try:
            pending = list(todo)
            while pending:
                if ray_address:
                    retry = [t for t, r in _ray_results(ray_address, config, pending, str(out), workers)
                             if not record_result(t, r)]  # fmt: skip
                    pending = retry
                    continue
                if pool is None:  # a pool after a broken one: the verdicts are settled, in the environment
                    pool, _ = _start_pool(config, min(workers, len(pending)))
                in_flight: list[ShardTask] = []  # set when a renderer process died: the pool is broken
                try:
                    futures = {pool.submit(_render_shard, t, str(out)): t for t in pending}
                    pending = []
                    while futures and not in_flight:
                        finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                        for future in finished:
                            task = futures.pop(future)
                            try:
                                result = future.result()
                            except BrokenProcessPool:
                                in_flight = [task, *futures.values()]
                                break
                            except Exception as exc:  # the shard's render raised
                                result = exc
                            if not record_result(task, result):
                                try:
                                    futures[pool.submit(_render_shard, task, str(out))] = task
                                except BrokenProcessPool:
                                    in_flight = [task, *futures.values()]
                                    break
                except BaseException:
                    # Ctrl-C, SIGTERM or an error that recurs: workers ignore SIGINT and would go on
                    # with their queued shards, so end them here rather than wait for them.
                    _stop_pool(pool)
                    raise
                processes = dict(getattr(pool, "_processes", None) or {})
                pool.shutdown()  # a broken pool: returns once its other processes are ended
                pool = None
                if in_flight:
                    pending, blamed = _after_pool_broke(out, processes, in_flight, record_result, summary)
                    unknown_deaths = 0 if blamed else unknown_deaths + 1
                    if unknown_deaths >= MAX_TRIES:
                        codes = ", ".join(sorted({_exit_reason(p.exitcode) for p in processes.values()}))
                        raise RuntimeError(f"renderer processes keep dying outside any shard ({codes})")
        except KeyboardInterrupt:
            interrupted = True
        except _StopRun:
            stopped = True
        except DiskFullError as exc:
            disk_full = exc
        finally:
            if bar is not None:
                bar.close()
        if (interrupted or stopped or disk_full) and not ray_address:  # our workers are ended: partial shards go
            for stale in out.rglob(TEMP_GLOB):
                stale.unlink(missing_ok=True)
        complete = len(done) == len(tasks)
        manifest["state"] = "complete" if complete else "incomplete"
        try:
            for split in {t.split for t in tasks}:
                with _disk_full_as_error(key_to_shard_path(out, split)):
                    write_key_to_shard(out, split, done)
            _write_json(manifest_path(out), manifest)
        except DiskFullError:
            if disk_full is None:
                raise
            # Still full: the manifest on disk is the last whole one; a shard it does not book yet
            # is read back and booked by the next run.
    summary.seconds = time.time() - start
    if disk_full is not None:
        raise disk_full
    if interrupted:
        raise KeyboardInterrupt(
            f"stopped: {len(done)} of {len(tasks)} shards complete; rerun the same command to resume"
        )
    if stopped:
        raise RuntimeError(f"render stopped: {'; '.join(summary.failed)}")
    if summary.failed:
        raise RuntimeError(
            f"{len(summary.failed)} shard(s) failed after {MAX_TRIES} tries: "
            + "; ".join(summary.failed)
            + "; the other shards are complete: rerun the same command to retry these"
        )
    return summary


def _start_pool(config: SceneConfig, workers: int) -> tuple[ProcessPoolExecutor, Any]:
    """A pool of `workers` renderer processes, started now (not at the first shard task).

    Returns:
        (pool, verdicts): for Mitsuba with its variant probes still unsettled, `verdicts` is
        the queue the workers wait on before building their renderers (_send_verdicts
        fills it); else None, and the workers inherit whatever verdicts there are.
    """
    context = multiprocessing.get_context("spawn")
    verdicts = None
    if config.render.renderer == "mitsuba":
        from synthgen.render.mitsuba import probes_settled

        verdicts = None if probes_settled() else context.Queue()
    workers = max(1, workers)
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init, initargs=(config, verdicts))
    for _ in range(workers):  # a spawning pool starts a process per submission it cannot hand to an idle one
        pool.submit(os.getpid)
    return pool, verdicts


def _send_verdicts(verdicts: Any, workers: int) -> None:
    """Settle the Mitsuba probes and hand their verdicts to each of `workers` waiting processes."""
    from synthgen.render.mitsuba import PROBED_ENV, settle_variant_probes

    settle_variant_probes()  # also sets $SYNTHGEN_MITSUBA_PROBED here, for pools started later
    for _ in range(max(1, workers)):
        verdicts.put(os.environ.get(PROBED_ENV, ""))


def _after_pool_broke(
    out: Path, processes: dict[int, Any], in_flight: list[ShardTask], record_result: Any, summary: RenderSummary
) -> tuple[list[ShardTask], bool]:
    """The shards to run again after a renderer process died, and whether a shard was blamed.

    The dead process's shard counts a try (record_result); the others in flight run again as they were.

    Every process of the pool is ended by now, so every temporary file is a dead one.
    """
    crashed = _crashed_shards(out, processes, in_flight)
    for stale in out.rglob(TEMP_GLOB):
        stale.unlink(missing_ok=True)
    again = []
    for task in in_flight:
        if task in crashed:
            if not record_result(task, _RendererDied(f"its renderer process died ({crashed[task]}) while writing it")):
                again.append(task)
        else:
            again.append(task)
    if not crashed:
        summary.retries += 1
    return again, bool(crashed)
