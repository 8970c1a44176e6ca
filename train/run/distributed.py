"""Training on several processes: torchrun detection, the process group, DDP and the rank helpers of train.run.loop.

A run launched by torchrun (`python -m torch.distributed.run --nproc_per_node N -m train ppn ...`)
has WORLD_SIZE, RANK and LOCAL_RANK in its environment; `session` then starts the process group
(gloo on the CPU, nccl when the run's device is CUDA; the environment variable
SYNTHGEN_DIST_BACKEND overrides it), puts each rank on cuda:LOCAL_RANK when the device is "cuda",
and ends the group when the block ends. Without torchrun, or with WORLD_SIZE 1, it starts
nothing and every helper is a no-op, so a single-process run is exactly what it was without
this module. A group already started by the caller is used as it is and left running.

The loop (train.run.loop) keeps these rules (docs/training-distributed.md):

- every rank builds the same network from the same seed; DDP averages the gradients, so the
  parameters stay identical; the BatchNorm buffers are rank 0's (DDP broadcasts them at each
  forward, and `Session.sync_buffers` once more at the end);
- `Session.every_rank` ends an epoch on all ranks when the first one runs out of full batches
  (train.data.streams deals whole shards to ranks, so ranks may hold different sample counts);
- rank 0 alone writes the run folder (run.json, checkpoints, log.csv, pictures) and validates;
  the other ranks wait at a barrier meanwhile.

Debug hook: with SYNTHGEN_TRAIN_TRACE=DIR each rank appends one JSON line per training step to
DIR/rank-R.jsonl ({"step", "epoch", "keys"}: the sample keys it trained on), one line per
checkpoint it writes ({"step", "saved": path}) and, at the end of
train_run, writes DIR/rank-R.final.json ({"rank", "world_size", "step", "state_sha256"}: a
hash of its model's state dict). tests/test_distributed.py reads them; nothing else does.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from synthgen.core.files import write_json_atomic

__all__ = [
    "BACKEND_ENV",
    "TRACE_ENV",
    "Session",
    "Trace",
    "batches_on_every_rank",
    "session",
    "state_sha256",
    "swapped_model",
]

BACKEND_ENV = "SYNTHGEN_DIST_BACKEND"
TRACE_ENV = "SYNTHGEN_TRAIN_TRACE"
# Long enough for rank 0's validation (the other ranks wait at a barrier); torch's NCCL default is 10 min.
TIMEOUT = timedelta(minutes=60)


@dataclass(frozen=True)
class Session:
    """This process's place among the ranks of a run (one rank and world_size 1 when not distributed).

    Attributes:
        rank, world_size, local_rank: as torchrun sets them (0, 1, 0 alone).
        backend: the process group's backend ("gloo", "nccl"), None when not distributed.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def distributed(self) -> bool:
        """More than one rank: the collectives below do something."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0, the one that writes the run folder."""
        return self.rank == 0

    def device(self, name: str | torch.device) -> str:
        """The device this rank runs on: "cuda" becomes cuda:LOCAL_RANK on a distributed run; others as given."""
        name = str(name)
        if self.distributed and name == "cuda":
            return f"cuda:{self.local_rank}"
        return name

    def wrap(self, model: torch.nn.Module, device: torch.device) -> torch.nn.Module | None:
        """`model` in DistributedDataParallel on a distributed run (parameters broadcast from rank 0), else None."""
        if not self.distributed:
            return None
        from torch.nn.parallel import DistributedDataParallel

        ids = [device.index] if device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=ids)

    def barrier(self) -> None:
        """Wait until every rank is here (no-op alone)."""
        if self.distributed:
            dist.barrier()

    def every_rank(self, flag: bool) -> bool:
        """True when `flag` is true on every rank (one all-reduce; `flag` itself alone)."""
        return self._reduce(not flag) == 0

    def any_rank(self, flag: bool) -> bool:
        """True when `flag` is true on some rank (one all-reduce; `flag` itself alone)."""
        return self._reduce(flag) > 0

    def broadcast_int(self, value: int) -> int:
        """Rank 0's `value` on every rank (`value` itself alone)."""
        if not self.distributed:
            return int(value)
        tensor = torch.tensor([int(value)], dtype=torch.int64, device=self._comm_device())
        dist.broadcast(tensor, src=0)
        return int(tensor.item())

    def sync_buffers(self, model: torch.nn.Module) -> None:
        """Give every rank rank 0's buffers (BatchNorm statistics), so all ranks hold the same model."""
        if self.distributed:
            for buffer in model.buffers():
                dist.broadcast(buffer.data, src=0)

    def _reduce(self, flag: bool) -> int:
        if not self.distributed:
            return int(flag)
        tensor = torch.tensor([int(flag)], dtype=torch.int64, device=self._comm_device())
        dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
        return int(tensor.item())

    def _comm_device(self) -> torch.device:
        return torch.device("cuda", torch.cuda.current_device()) if self.backend == "nccl" else torch.device("cpu")


def _current() -> Session:
    rank, world = dist.get_rank(), dist.get_world_size()
    local = int(os.environ.get("LOCAL_RANK", rank))
    return Session(rank, world, local, str(dist.get_backend()))


@contextmanager
def session(device: str | torch.device = "cpu") -> Iterator[Session]:
    """The run's Session: starts the process group under torchrun (module docstring) and ends it on exit.

    Args:
        device: the run's device name ("cpu", "cuda", "cuda:i"); picks the backend (nccl for CUDA).

    Raises:
        ValueError: WORLD_SIZE > 1 without RANK (not a torchrun environment), naming the variables.
    """
    if dist.is_available() and dist.is_initialized():
        yield _current()
        return
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        yield Session()
        return
    if "RANK" not in os.environ or not dist.is_available():
        raise ValueError(
            f"WORLD_SIZE={world} but RANK is not set (or torch.distributed is missing); "
            "launch with `python -m torch.distributed.run --nproc_per_node N -m train ...`"
        )
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    cuda = str(device).startswith("cuda")
    backend = os.environ.get(BACKEND_ENV) or ("nccl" if cuda else "gloo")
    if cuda and torch.cuda.is_available():
        torch.cuda.set_device(Session(rank, world, local).device(device))
    dist.init_process_group(backend, timeout=TIMEOUT)
    try:
        yield Session(rank, world, local, backend)
    finally:
        dist.destroy_process_group()


@contextmanager
def swapped_model(method: Any, model: torch.nn.Module | None) -> Iterator[None]:
    """Within the block `method.model` is `model` (the DDP wrapper of a training step); None: unchanged.

    The method's own model stays the bare module outside the block, so its state_dict,
    predict and load_weights (train.method.Method) never see the wrapper.
    """
    if model is None:
        yield
        return
    bare = method.model
    method.model = model
    try:
        yield
    finally:
        method.model = bare


def batches_on_every_rank(loader: Iterable[Any], run: Session) -> Iterator[Any]:
    """The loader's batches while every rank still has one: an epoch ends for all ranks together."""
    batches = _iterator_whole(loader)
    while True:
        batch = next(batches, None)
        if not run.every_rank(batch is not None):
            return
        yield batch


def _iterator_whole(loader: Iterable[Any]) -> Iterator[Any]:
    """iter(loader), with Ctrl-C and SIGTERM held until it returns, then handled as they would have been.

    A DataLoader with workers starts them inside iter(). A KeyboardInterrupt raised there leaves torch
    a half-built iterator whose __del__ prints an AttributeError traceback to stderr. The signal is
    handled once the iterator is whole, and it then shuts its workers down cleanly.
    """
    if threading.current_thread() is not threading.main_thread():
        return iter(loader)
    held: list[tuple[int, Any]] = []
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    previous = {sig: h for sig, h in previous.items() if h is not None}  # None: not set from Python, left alone
    for sig in previous:
        signal.signal(sig, lambda signum, frame: held.append((signum, frame)))
    try:
        batches = iter(loader)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    for signum, frame in held[:1]:
        handler = previous[signum]
        if callable(handler):
            handler(signum, frame)  # e.g. Python's default: KeyboardInterrupt
        elif handler == signal.SIG_DFL:
            signal.raise_signal(signum)
    return batches


def state_sha256(model: torch.nn.Module) -> str:
    """sha256 of a model's state dict (names, then the raw bytes of each tensor, in order)."""
    digest = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


class Trace:
    """The SYNTHGEN_TRAIN_TRACE hook (module docstring); does nothing when the variable is unset."""

    def __init__(self, run: Session, folder: str | None = None):
        folder = os.environ.get(TRACE_ENV) if folder is None else folder
        self.run = run
        self.folder = Path(folder) if folder else None
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)

    def batch(self, step: int, epoch: int, keys: list[str]) -> None:
        """Record the keys a rank trains step `step` on."""
        if self.folder is not None:
            with (self.folder / f"rank-{self.run.rank}.jsonl").open("a") as f:
                f.write(json.dumps({"step": step, "epoch": epoch, "keys": list(keys)}) + "\n")

    def saved(self, step: int, path: Path) -> None:
        """Record that this rank wrote the checkpoint `path` (rank 0 alone should)."""
        if self.folder is not None:
            with (self.folder / f"rank-{self.run.rank}.jsonl").open("a") as f:
                f.write(json.dumps({"step": step, "saved": str(path)}) + "\n")

    def final(self, step: int, model: torch.nn.Module) -> None:
        """Record the hash of a rank's model at the end of training."""
        if self.folder is not None:
            write_json_atomic(
                self.folder / f"rank-{self.run.rank}.final.json",
                {"rank": self.run.rank, "world_size": self.run.world_size, "step": step,
                 "state_sha256": state_sha256(model)},
            )  # fmt: skip
