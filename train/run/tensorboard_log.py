"""A training run's TensorBoard events: RUN/tensorboard/, written beside RUN/log.csv.

`tensorboard --logdir RUN/tensorboard` (or a folder of runs) shows what log.csv has, row for row
(train.run.loop writes both from the same values):

    train/<field>   every "train" row: "loss" (the total) and the method's log_fields (PPN: pose_mm, conf)
    lr              that row's learning rate
    samples_per_s   training images per wall second over that row's window (validation time left out)
    val/<metric>    every "val" row: train.run.loop.VAL_FIELDS (percent)
    learning_curve  image: RUN/learning_curve.png at the end of training (train.run.loop)
    predictions     image: RUN/predictions.png after the final evaluation (train.run.workflow)

The event file is opened at the first write, so a run that fails before logging anything leaves no
RUN/tensorboard/. A resumed run appends a new event file to the same folder and, through
`resume(step)`, has TensorBoard drop what an earlier session logged after the checkpoint it resumed
from (as `_truncate_log` does for log.csv). A disabled RunEvents (a non-main torchrun rank) writes
nothing and every call is a no-op.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

__all__ = ["EVENTS_DIR", "RunEvents"]

EVENTS_DIR = "tensorboard"  # RUN/tensorboard/


class RunEvents:
    """The TensorBoard writer of one run folder (module docstring); a context manager that closes it."""

    def __init__(self, run_dir: str | Path, enabled: bool = True) -> None:
        self.log_dir = Path(run_dir) / EVENTS_DIR
        self.enabled = enabled
        self._writer: Any = None
        self._purge_step: int | None = None

    def resume(self, step: int) -> None:
        """This session continues from a checkpoint at `step`: earlier sessions' events after it are dropped."""
        if step > 0:
            self._purge_step = step + 1  # log.csv keeps its rows up to `step` inclusive

    def _scalars(self, step: int, values: Mapping[str, Any], prefix: str = "") -> None:
        writer = self._open()
        if writer is None:
            return
        for name, value in values.items():
            if value is None or value == "":
                continue
            writer.add_scalar(prefix + name, float(value), step)

    def train_row(
        self, step: int, values: Mapping[str, Any], lr: float | None = None, samples_per_s: float | None = None
    ) -> None:
        """A "train" row of log.csv: `values` (loss and the method's log fields) as train/<field>, lr, samples_per_s."""
        self._scalars(step, values, "train/")
        self._scalars(step, {"lr": lr, "samples_per_s": samples_per_s})

    def validation(self, step: int, metrics: Mapping[str, Any]) -> None:
        """A "val" row of log.csv: each metric as val/<metric> (None, e.g. a metric not computed, is left out)."""
        self._scalars(step, metrics, "val/")

    def image(self, tag: str, png_path: str | Path, step: int) -> None:
        """A PNG (RUN/learning_curve.png, RUN/predictions.png) as image `tag` at `step`; a missing file is skipped."""
        png_path = Path(png_path)
        if not self.enabled or not png_path.is_file():
            return
        from PIL import Image

        with Image.open(png_path) as picture:
            pixels = np.asarray(picture.convert("RGB"))
        self._open().add_image(tag, pixels, step, dataformats="HWC")

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        """Write out and close the event file; safe to call more than once (a later write opens a new file)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def _open(self) -> Any:
        if not self.enabled:
            return None
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter  # imported when first needed: it loads tensorboard

            self._writer = SummaryWriter(log_dir=str(self.log_dir), purge_step=self._purge_step)
            self._purge_step = None
        return self._writer

    def __enter__(self) -> RunEvents:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.close()
