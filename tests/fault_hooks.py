"""Faults at exact points of a render, for tests/test_faults.py: ShardHooks that end a renderer process.

`FaultAt.parse("ACTION:POINT:WHEN")`: ACTION is "kill" (SIGKILL the driver and this process: a
run killed outright), "die" (SIGKILL this renderer process only) or "exit" (os._exit(70) of this
renderer process). POINT is a hook point of synthgen.dataset.shard_task: "render" (before a
sample is rendered), "write" (all samples added, before the shard is finished, fsynced and
renamed) or "rename" (right after the rename, before the driver books the shard). WHEN is N (the
Nth time this process reaches POINT) or sS (every time it reaches POINT in global shard S).

`main` is `synthgen render SCENE --out OUT --workers N` with such a fault given to run_render;
a test runs it in a process of its own (the renderer processes must import this module, so its
folder is on their path):
    python -c "import sys, fault_hooks; sys.exit(fault_hooks.main(sys.argv[1:]))" SCENE OUT N FAULT
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
from dataclasses import dataclass
from typing import Literal

from synthgen.dataset.shard_task import HookPoint, ShardHooks

ACTIONS, POINTS = ("kill", "die", "exit"), ("render", "write", "rename")


@dataclass
class FaultAt(ShardHooks):
    """End a renderer process when it reaches `point` the `nth` time, or in global shard `shard`."""

    action: Literal["kill", "die", "exit"]
    point: HookPoint
    nth: int | None = None
    shard: int | None = None
    hits: int = 0  # times this process reached `point` (each renderer process has its own copy)

    def __post_init__(self) -> None:
        if self.action not in ACTIONS or self.point not in POINTS or (self.nth is None) == (self.shard is None):
            raise ValueError(
                f"fault {self.action}:{self.point} (nth {self.nth}, shard {self.shard}): expected ACTION:POINT:WHEN "
                f"with ACTION one of {ACTIONS}, POINT one of {POINTS}, WHEN N (the Nth time) or sS (in shard S)"
            )

    @classmethod
    def parse(cls, spec: str) -> FaultAt:
        """The fault an ACTION:POINT:WHEN string names (module docstring), e.g. "kill:rename:2" or "die:render:s1"."""
        action, _, rest = spec.partition(":")
        point, _, when = rest.partition(":")
        nth = int(when) if when.isdigit() and int(when) > 0 else None
        shard = int(when[1:]) if when[:1] == "s" and when[1:].isdigit() else None
        return cls(action, point, nth, shard)

    def at(self, point: HookPoint, shard: int) -> None:
        if point != self.point:
            return
        if self.nth is not None:
            self.hits += 1
            if self.hits != self.nth:
                return
        elif shard != self.shard:
            return
        if self.action == "exit":
            os._exit(70)
        parent = multiprocessing.parent_process()
        if self.action == "kill" and parent is not None:
            os.kill(parent.pid, signal.SIGKILL)
        os.kill(os.getpid(), signal.SIGKILL)


def main(argv: list[str]) -> int:
    """SCENE OUT WORKERS FAULT: render as `synthgen render` does, with the fault; its exit code and messages."""
    from synthgen.dataset.pipeline import run_render
    from synthgen.scene.config import load_scene_config

    scene, out, workers, fault = argv
    try:
        summary = run_render(load_scene_config(scene), out, int(workers), progress=False, hooks=FaultAt.parse(fault))
    except RuntimeError as exc:
        print(f"synthgen: error: {exc}", file=sys.stderr)
        return 1
    print(summary.line())
    return 0
