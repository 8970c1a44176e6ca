"""The method interface: what one network contributes to training and evaluation.

The trainer's loop (train.run.loop) and evaluation (train.evaluation.evaluate) are generic; everything that
depends on the network goes through a `MethodSpec` (registered by name in train.registry.METHODS)
and the `Method` it builds:

    config      spec.new_config(settings, num_classes) -> method_config, a JSON dict stored in
                RUN/run.json as {"method": spec.name, "method_config": {...}};
                spec.input_size(method_config) -> the square network input side (pixels)
    build       spec.build(method_config, MethodContext) -> Method (a fresh network)
    targets     Method.targets(batch) -> its targets type (PPN: train.ppn.targets.PPNTargets; the
                two-stage PPN: train.ppn.objectness.GridTargets; MARN and e2e: None)
    loss        Method.loss_terms(batch, targets, StepInfo) -> {"total": ..., other terms}
    optimise    Method.parameter_groups() -> ParameterGroup per part of the model: which
                parameters follow the run's learning-rate schedule and which keep the base rate
    log         Method.log_fields, Method.log_values(mean terms) -> its RUN/log.csv columns
    predict     Method.predict(images, K) -> Prediction: detections (class, confidence, pose) per image
    classify    Method.predicted_classes(prediction, b, K, translations) -> a class per instance, or None
    checkpoint  Method.state_dict() / load_state_dict(state); Method.load_weights(path)

A batch is a train.data.batch.Batch at the method's input size (train.data.streams.make_loader with
input_size): image (B, 3, N, N) float in [0, 1], K (B, 3, 3) of the input, K_source of the
stored image, and the instances obj_ids, R, t (metres, camera frame), valid (docs/architecture.md,
"Trainer"); its attributes give the shapes. PPN is the first method (train.ppn.method); further
methods register in train/registry.py.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np
import torch

from train.data.batch import Batch, TensorSample
from train.data.objects import ObjectSet
from train.data.pose_stats import PoseStatistics

__all__ = [
    "Detection",
    "Method",
    "MethodContext",
    "MethodSpec",
    "ParameterGroup",
    "Prediction",
    "StepInfo",
    "changed_options",
]

LR_SCHEDULES = ("cosine", "constant")
TargetsT = TypeVar("TargetsT")  # what a method's targets are (Method.targets -> Method.loss_terms)


@dataclass(frozen=True)
class Detection:
    """One detected object: class index, confidence, pose (R (3, 3), t (3,) metres), grid cell (x, y)."""

    class_index: int
    confidence: float
    R: torch.Tensor
    t: torch.Tensor
    cell: tuple[int, int]


@dataclass(frozen=True)
class MethodContext:
    """What a method is built with.

    Attributes:
        settings: the run's train.run.run_folder.TrainSettings (a method reads the fields it needs,
            e.g. pose_loss, loss_points, conf_threshold, seed).
        objects: the run's classes (index k = the network's class k), metres.
        stats: the run's training-set pose statistics (reference depth and focal length).
        device: where the network runs.
        models_dir: the BOP models folder the classes came from (a method that renders reads it).
    """

    settings: Any
    objects: ObjectSet
    stats: PoseStatistics
    device: torch.device
    models_dir: str | None = None


@dataclass(frozen=True)
class StepInfo:
    """Where a training step is in the schedule (train.run.loop); a method's loss may depend on it.

    Attributes:
        step: steps done before this one (0-based).
        planned_steps: the steps the run plans in all (fixed by --epochs or --max-minutes).
        late: the schedule's late phase (step >= settings.late_conf_fraction * planned_steps),
            e.g. PPN's confidence weights switch to lambda = 1 there.
        epoch: the epoch the step is in (0-based; MARN's FlowNetS is frozen for the first ones).
    """

    step: int
    planned_steps: int
    late: bool
    epoch: int = 0


@dataclass(frozen=True)
class ParameterGroup:
    """Parameters the optimiser treats alike (one Adam param group).

    Attributes:
        name: a label for logs and errors ("ppn", "crop_head").
        params: the parameters.
        schedule: "cosine" (the run's schedule, train.run.loop) or "constant" (the base rate throughout).

    Raises:
        ValueError: an unknown schedule.
    """

    name: str
    params: tuple[torch.nn.Parameter, ...]
    schedule: str = "cosine"

    def __post_init__(self) -> None:
        if self.schedule not in LR_SCHEDULES:
            raise ValueError(f"ParameterGroup {self.name!r}: schedule must be one of {list(LR_SCHEDULES)}")


@dataclass(frozen=True)
class Prediction:
    """A method's output for a batch of B images.

    Attributes:
        detections: per image, its detections (train.method.Detection: class index, confidence,
            R (3, 3), t (3,) metres on the CPU), most confident first.
        raw: the method's own per-image output for its other hooks (PPN: train.ppn.decode.PPNPoses).
    """

    detections: list[list[Detection]]
    raw: Any = None


class Method(Protocol[TargetsT]):
    """A network and everything training and evaluation need from it (module docstring); generic in its targets.

    Attributes:
        name: the registry name ("ppn"), stored in run.json.
        label: a short human name for logs and pictures ("PPN tiny").
        config: the JSON method_config it was built from.
        model: the torch module the optimiser trains and checkpoints hold.
        input_size: the square network input side, pixels; None: images as stored.
        log_fields: the method's columns in RUN/log.csv, in order (after "loss").
        detects: whether `predict` finds objects in images (PPN); a refiner (MARN) needs initial
            poses instead, so the loop skips its detection validation.
    """

    name: str
    label: str
    config: dict[str, Any]
    model: torch.nn.Module
    input_size: int | None
    log_fields: tuple[str, ...]
    detects: bool

    def initialise_new_run(self) -> str | None:
        """Anything a new run starts from besides --weights (e2e: its source runs); a log line or None."""
        ...

    def sample_hook(self, train: bool) -> Callable[[TensorSample, np.random.Generator], TensorSample] | None:
        """Its loaders' sample hook (train.data.streams.StreamOptions.sample_hook; None: the samples as they are)."""
        ...

    def targets(self, batch: Batch) -> TargetsT:
        """Training targets of a collated batch (on the CPU is fine; the loss moves them)."""
        ...

    def loss_terms(self, batch: Batch, targets: TargetsT, step: StepInfo) -> dict[str, torch.Tensor]:
        """Forward pass and loss of a batch: scalar tensors, "total" (what is minimised) and named terms."""
        ...

    def log_values(self, terms: Mapping[str, float]) -> dict[str, float]:
        """The log_fields' values from the loss terms averaged over a log window."""
        ...

    def parameter_groups(self) -> list[ParameterGroup]:
        """The model's parameters, each exactly once, grouped by learning-rate schedule."""
        ...

    def predict(self, images: torch.Tensor, K: torch.Tensor) -> Prediction:
        """Detections for (B, 3, N, N) input images with (B, 3, 3) input intrinsics (no grad, eval mode)."""
        ...

    def predicted_classes(
        self, prediction: Prediction, index: int, K: torch.Tensor, translations: Sequence[np.ndarray]
    ) -> list[int] | None:
        """The class index the method predicts at each ground-truth instance of image `index` (for the
        classification accuracy), given the input K (3, 3) and the instances' t (metres); None: no such output."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint stores of the method (its model's state dict)."""
        ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore `state_dict()`."""
        ...

    def load_weights(self, path: str | Path) -> str:
        """Initialise from a local weight file (--weights); returns a line for the log."""
        ...


@dataclass(frozen=True)
class MethodSpec:
    """A registry entry (train.registry.METHODS): how to configure and build one method.

    Attributes:
        name: the registry name, also the `python -m train NAME` command.
        summary: one line for the CLI help.
        configs: the named sizes `--config` offers (the first is not necessarily the default;
            TrainSettings.config is).
        new_config: (settings, num_classes) -> method_config (JSON) for a new run.
        input_size: method_config -> the square network input side, pixels.
        build: (method_config, MethodContext) -> a Method with a freshly initialised network.
    """

    name: str
    summary: str
    configs: tuple[str, ...]
    new_config: Callable[[Any, int], dict[str, Any]]
    input_size: Callable[[Mapping[str, Any]], int]
    build: Callable[[Mapping[str, Any], MethodContext], Method]


def changed_options(current: Mapping[str, Any], asked: Mapping[str, Any]) -> list[str]:
    """One "key: stored -> asked" per asked option (None: not asked) that differs from a run's config.

    `current` is the stored method_config read with its defaults; what a resume with other CLI
    options is refused with (train.__main__).
    """
    return [f"{k}: {current.get(k)!r} -> {v!r}" for k, v in asked.items() if v is not None and current.get(k) != v]
