"""Process lifecycle: workers that die with their parent, SIGTERM as Ctrl-C, ending a pool now.

The rules every long-running synthgen job shares (`synthgen render`'s renderer pool, the
trainer's DataLoader workers): a worker never outlives the process that started it, a
SIGTERM (`kill`, a batch scheduler, a container stop) stops a run the way Ctrl-C does, and a
pool that must stop is ended at once rather than waited for.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from multiprocessing.process import BaseProcess
from typing import Any

__all__ = ["exit_reason", "exit_with_parent", "pid_alive", "pool_processes", "sigterm_as_interrupt", "stop_pool"]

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


def pool_processes(pool: ProcessPoolExecutor) -> dict[int, BaseProcess]:
    """pid -> process of a pool's worker processes now (a copy; empty once the pool has none)."""
    return dict(getattr(pool, "_processes", None) or {})


def stop_pool(pool: ProcessPoolExecutor, grace_s: float = 5.0) -> None:
    """End a pool's worker processes now (SIGTERM, then SIGKILL after grace_s) and drop its queued tasks.

    Whatever the workers were writing is left as it is: for atomic writers
    (synthgen.core.files) only temporary files, which the next run removes.
    """
    processes = list(pool_processes(pool).values())
    for process in processes:
        process.terminate()
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.kill()
            process.join()
    pool.shutdown(wait=False, cancel_futures=True)


def exit_reason(exitcode: int | None) -> str:
    """How a process ended, from its exitcode: "killed by SIGKILL", "exit code 70", ..."""
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


def pid_alive(pid: int) -> bool:
    """Whether a process of this id runs (one of another user counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True
