"""Training one variant of a sweep in its own process: the shared step of bench/rotation_experiments.py
and bench/marn_ablation.py.

`train_once` runs a `python -m train ...` command for RUN with OMP/MKL threads set, its output
appended to RUN/stdout.txt, and records the wall time in RUN/wall_s.txt; a run whose `done` file
exists is not trained again, so an interrupted sweep resumes where it stopped.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def train_once(args: list[str], out: Path, threads: int, done: Path) -> float:
    """Run `python -m train ARGS` unless `done` exists; the wall seconds (NaN when never recorded).

    Raises:
        subprocess.CalledProcessError: the command failed (its output is in OUT/stdout.txt).
    """
    took = out / "wall_s.txt"
    if not done.exists():
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        out.mkdir(parents=True, exist_ok=True)
        start = time.monotonic()
        with (out / "stdout.txt").open("a") as log:
            subprocess.run([sys.executable, "-m", "train", *args], cwd=REPO, env=env, stdout=log,
                           stderr=subprocess.STDOUT, check=True)  # fmt: skip
        took.write_text(f"{time.monotonic() - start:.1f}\n")
    return float(took.read_text()) if took.exists() else float("nan")


def checkpoint_steps(out: Path) -> int:
    """The training steps of RUN's last checkpoint."""
    import torch

    return int(torch.load(out / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)["state"]["step"])
