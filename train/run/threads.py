"""CPU threads of a training process: how many torch uses, and OpenMP's passive waiting.

On a CPU, torch's intra-op threads are OpenMP threads (libgomp). With the default wait policy a
thread that finishes its share spins for a while before it sleeps; on 2 cores shared with another
busy process (a loader worker, a renderer, another job) the spinning threads take the cores the
others need: beside another job, a training step with 2 threads took 6.5x as long with the
default waiting as with passive waiting (BENCHMARKS.md, "Training step").
`OMP_WAIT_POLICY=PASSIVE` makes them sleep at once. libgomp reads it when it is loaded (with torch),
so it must be in the environment before the process imports torch: the CLI entry points
(`python -m train`, `synthgen-train`, `python -m train.demo`: their main() called without argv) run
`reexec_with_passive_wait` first, which starts the same command again once with it set, unless
the caller set OMP_WAIT_POLICY already (any value is kept: `OMP_WAIT_POLICY=ACTIVE python -m
train ...` measures the spinning). Nothing here writes
os.environ; the DataLoader workers inherit the variable from the process environment.

The thread count is set explicitly (`apply_threads`): `default_threads` is the cores this process
may run on (os.sched_getaffinity) less one per DataLoader worker that renders (--online), at
least 1; shard-reading workers decode a batch in a small part of a step and count for nothing.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

__all__ = ["WAIT_POLICY_ENV", "apply_threads", "available_cores", "default_threads", "reexec_with_passive_wait"]

WAIT_POLICY_ENV = "OMP_WAIT_POLICY"


def available_cores() -> int:
    """The number of CPU cores this process may run on (its affinity mask; os.cpu_count() where there is none)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no sched_getaffinity (macOS)
        return os.cpu_count() or 1


def default_threads(workers: int, renders: bool) -> int:
    """torch's intra-op threads for a training process with `workers` DataLoader workers (module docstring).

    Args:
        workers: DataLoader worker processes. renders: whether they render (--online), each then
            keeping a core busy.
    """
    return max(1, available_cores() - (workers if renders else 0))


def apply_threads(threads: int) -> int:
    """Set torch's intra-op threads to `threads` and its inter-op threads to 1; returns `threads`.

    The inter-op pool can be sized only before its first use; a process that used it already
    keeps its size (the training step runs no inter-op work).

    Raises:
        ValueError: threads < 1.
    """
    import torch

    if threads < 1:
        raise ValueError(f"--threads must be at least 1, got {threads}")
    torch.set_num_threads(threads)
    if torch.get_num_interop_threads() != 1:
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # the inter-op pool already started: torch allows sizing it once
            pass
    return threads


def reexec_with_passive_wait(module: str, argv: Sequence[str] | None = None) -> None:
    """Run `python -m module argv` again in this process with OMP_WAIT_POLICY=PASSIVE, unless it is set.

    Returns without doing anything when the environment has OMP_WAIT_POLICY (any value, so the
    re-run happens once); otherwise it does not return (os.execve). Call it where a command starts
    as a program, before anything imports torch.
    """
    if WAIT_POLICY_ENV in os.environ:
        return
    args = sys.argv[1:] if argv is None else list(argv)
    env = {**os.environ, WAIT_POLICY_ENV: "PASSIVE"}
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, "-m", module, *args], env)
