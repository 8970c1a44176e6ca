"""`synthgen render`'s local backend: a pool of renderer processes, and what happens when one dies.

Each worker process owns one renderer (Blender's Python is not thread-safe) and keeps it for
every shard task (synthgen.dataset.shard_task). The pool is started before the driver writes
the models folder and the manifest, so the workers build their samplers meanwhile; for Mitsuba
they build their renderers once the driver's variant probes have settled, with the verdicts it
sends them (`send_verdicts`), and probe nothing themselves.

A renderer process that dies (a segfault, an out-of-memory kill) breaks the pool: a new one is
started. The shard the dead process was writing (found by the process id in its temporary file
name) counts a try; the other shards in flight run again without one. Pool breaks that no shard
can be blamed for, MAX_TRIES in a row, stop the run.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import signal
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.process import BaseProcess
from multiprocessing.queues import Queue
from pathlib import Path

from synthgen.core.files import TEMP_GLOB
from synthgen.core.processes import exit_reason, pool_processes, stop_pool
from synthgen.dataset.shard_task import (
    MAX_TRIES,
    Booking,
    RendererDied,
    RenderJob,
    ShardTask,
    init_worker,
    render_shard,
)
from synthgen.render.mitsuba_variants import VariantVerdicts, probes_settled, settle_variant_probes

__all__ = ["run_on_pool", "send_verdicts", "start_pool"]

_VERDICT_WAIT_S = 600.0  # seconds a worker waits for the driver's Mitsuba probe verdicts


def _init_pool_worker(job: RenderJob, verdicts: VariantVerdicts | Queue | None) -> None:
    """The pool initializer: `init_worker`, with the verdicts given or, from a queue, waited for."""
    if verdicts is None or isinstance(verdicts, VariantVerdicts):
        init_worker(job.config, job.hooks, verdicts)
    else:
        init_worker(job.config, job.hooks, lambda: _receive_verdicts(verdicts))


def _receive_verdicts(verdicts: Queue) -> VariantVerdicts:
    """The driver's verdicts from the pool's queue, once it sends them (send_verdicts).

    Raises:
        RuntimeError: none came in _VERDICT_WAIT_S seconds.
    """
    try:
        return verdicts.get(timeout=_VERDICT_WAIT_S)
    except queue.Empty:
        raise RuntimeError(f"no Mitsuba variant verdicts from the driver in {_VERDICT_WAIT_S:.0f} s") from None


def start_pool(job: RenderJob, workers: int) -> tuple[ProcessPoolExecutor, Queue | None]:
    """A pool of `workers` renderer processes, started now (not at the first shard task).

    Returns:
        (pool, waiting): for Mitsuba with its variant probes still unsettled, `waiting` is
        the queue the workers wait on before building their renderers (`send_verdicts`
        fills it); else None, and the workers were given the settled verdicts, if any.
    """
    context = multiprocessing.get_context("spawn")
    waiting, given = None, None
    if job.config.render.renderer == "mitsuba":
        if probes_settled():
            given = settle_variant_probes()
        else:
            waiting = context.Queue()
    workers = max(1, workers)
    pool = ProcessPoolExecutor(
        workers,
        mp_context=context,
        initializer=_init_pool_worker,
        initargs=(job, waiting if waiting is not None else given),
    )
    for _ in range(workers):  # a spawning pool starts a process per submission it cannot hand to an idle one
        pool.submit(os.getpid)
    return pool, waiting


def send_verdicts(waiting: Queue, verdicts: VariantVerdicts, workers: int) -> None:
    """Hand `verdicts` (settle_variant_probes) to each of `workers` processes waiting on the queue `waiting`."""
    for _ in range(max(1, workers)):
        waiting.put(verdicts)


def run_on_pool(pool: ProcessPoolExecutor | None, job: RenderJob, tasks: list[ShardTask], booking: Booking) -> None:
    """Render `tasks` on `pool` (or a new one), booking each result, until every task is booked.

    A pool that breaks is replaced (module docstring). The pool is shut down on return; on an
    exception (Ctrl-C, SIGTERM, an error that recurs) its processes are ended at once.

    Raises:
        RuntimeError: renderer processes died MAX_TRIES times in a row outside any shard.
    """
    pending, unknown_deaths = list(tasks), 0  # unknown: pool breaks that no shard could be blamed for
    while pending:
        if pool is None:  # a pool after a broken one: the verdicts are settled by now
            pool, _ = start_pool(job, min(job.workers, len(pending)))
        try:
            in_flight = _run_until_broken(pool, pending, str(job.out), booking)
        except BaseException:
            # Ctrl-C, SIGTERM or an error that recurs: workers ignore SIGINT and would go on
            # with their queued shards, so end them here rather than wait for them.
            stop_pool(pool)
            raise
        processes = pool_processes(pool)
        pool.shutdown()  # a broken pool: returns once its other processes are ended
        pool, pending = None, []
        if in_flight:
            pending, blamed = _after_pool_broke(job.out, processes, in_flight, booking)
            unknown_deaths = 0 if blamed else unknown_deaths + 1
            if unknown_deaths >= MAX_TRIES:
                codes = ", ".join(sorted({exit_reason(p.exitcode) for p in processes.values()}))
                raise RuntimeError(f"renderer processes keep dying outside any shard ({codes})")


def _run_until_broken(
    pool: ProcessPoolExecutor, tasks: list[ShardTask], out_dir: str, booking: Booking
) -> list[ShardTask]:
    """Submit `tasks`, book each result, resubmit those to run again; [] when all are booked.

    Returns:
        The tasks in flight when a renderer process died and broke the pool (to run again).
    """
    futures: dict[Future, ShardTask] = {pool.submit(render_shard, t, out_dir): t for t in tasks}
    while futures:
        finished, _ = wait(futures, return_when=FIRST_COMPLETED)
        for future in finished:
            task = futures.pop(future)
            try:
                result = future.result()
            except BrokenProcessPool:
                return [task, *futures.values()]
            except Exception as exc:  # the shard's render raised
                result = exc
            if not booking.book(task, result):
                try:
                    futures[pool.submit(render_shard, task, out_dir)] = task
                except BrokenProcessPool:
                    return [task, *futures.values()]
    return []


def _after_pool_broke(
    out: Path, processes: dict[int, BaseProcess], in_flight: list[ShardTask], booking: Booking
) -> tuple[list[ShardTask], bool]:
    """The shards to run again after a renderer process died, and whether a shard was blamed.

    The dead process's shard counts a try (booking.book); the others in flight run again as they were.
    Every process of the pool is ended by now, so every temporary file is a dead one.
    """
    crashed = _crashed_shards(out, processes, in_flight)
    for stale in out.rglob(TEMP_GLOB):
        stale.unlink(missing_ok=True)
    again = []
    for task in in_flight:
        if task in crashed:
            if not booking.book(task, RendererDied(f"its renderer process died ({crashed[task]}) while writing it")):
                again.append(task)
        else:
            again.append(task)
    if not crashed:
        booking.count_unblamed_retry()
    return again, bool(crashed)


def _crashed_shards(out: Path, processes: dict[int, BaseProcess], in_flight: list[ShardTask]) -> dict[ShardTask, str]:
    """The shards in flight whose renderer process died on its own, with how it died.

    After a pool breaks, ProcessPoolExecutor SIGTERMs its other processes; the one that died
    first has another exit code. Its shard is the one whose temporary file carries its pid
    (synthgen.core.files.temp_path: .NAME.tmp-PID-TOKEN). Empty when no shard is known (a
    process died between shards, or was itself ended by SIGTERM).
    """
    dead = {
        pid: exit_reason(p.exitcode) for pid, p in processes.items() if p.exitcode not in (None, 0, -signal.SIGTERM)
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
