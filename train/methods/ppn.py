"""PPN as a training method: the Pose Proposal Network (train.models.ppn) behind train.methods.base.Method.

Wiring only; the pieces are the existing ones:

    config   train.models.ppn.PPNConfig (run.json "method_config" = its fields; settings.config
             names the size, "tiny" or "full")
    targets  train.targets.build_ppn_targets: per-cell, per-class grid targets
    loss     train.decode.decode_poses, then train.losses.ppn_loss (Eqs. 3.7-3.9) with
             settings.pose_loss, settings.loss_points model points per class and, in the
             schedule's late phase, lambda = 1 on every cell
    log      "pose_mm" (L_pose, millimetres) and "conf" (L_conf)
    predict  decode_poses + train.decode.detect (threshold settings.conf_threshold, per-class NMS)
    classify the class with the highest confidence at each instance's centre cell
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train.decode import PPNPoses, decode_poses, detect
from train.losses import PPNLossWeights, ppn_loss
from train.methods.base import MethodContext, MethodSpec, Prediction, StepInfo
from train.models.ppn import PPN, PPN_CONFIGS, PPNConfig, ppn_config
from train.objects import ObjectSet
from train.targets import build_ppn_targets, centre_cells

__all__ = ["SPEC", "PPNMethod", "box_corners", "predicted_classes_at_centres"]


def box_corners(objects: ObjectSet) -> torch.Tensor:
    """(C, 8, 3) float32 bounding-box corners of the run's classes, metres."""
    return torch.stack([torch.from_numpy(c.box_corners) for c in objects.classes])


def predicted_classes_at_centres(
    conf: torch.Tensor, K: torch.Tensor, translations: Sequence[np.ndarray], input_size: int
) -> list[int]:
    """Class index with the highest confidence at each instance's centre cell.

    Args:
        conf: (C, S, S) one image's confidences. K: (3, 3) of the network input.
        translations: each instance's t (3,), metres. input_size: the input side, pixels.
    """
    S = conf.shape[-1]
    out = []
    for t in translations:
        cell, _ = centre_cells(K.double(), torch.as_tensor(t), input_size, S)
        gx, gy = int(cell[0]), int(cell[1])
        out.append(int(conf[:, gy, gx].argmax()))
    return out


def _class_tensors(objects: ObjectSet, n: int, seed: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(C, n, 3) model points (a seeded random subset per class, metres) and (C,) symmetric flags."""
    rng = np.random.default_rng(seed)
    pts = []
    for c in objects.classes:
        idx = rng.choice(len(c.points), size=min(n, len(c.points)), replace=False)
        pts.append(torch.from_numpy(c.points[idx]))
    return torch.stack(pts).to(device), torch.tensor([c.symmetric for c in objects.classes], device=device)


class PPNMethod:
    """The PPN method (module docstring); satisfies train.methods.base.Method.

    Args:
        config: the architecture (num_classes = the run's classes).
        context: settings, classes, pose statistics (depth_ref, focal_ref) and device.
        model: a module with PPN's raw outputs (train.models.ppn.PPN.forward); default: a new
            PPN(config), initialised from torch's global generator.
    """

    name = "ppn"
    log_fields = ("pose_mm", "conf")

    def __init__(self, config: PPNConfig, context: MethodContext, model: torch.nn.Module | None = None):
        self.ppn_config = config
        self.settings = context.settings
        self.objects = context.objects
        self.stats = context.stats
        self.device = torch.device(context.device)
        self.model = (PPN(config) if model is None else model).to(self.device)
        self.loss_weights = PPNLossWeights()
        self.conf_threshold = float(self.settings.conf_threshold)
        self._table = torch.from_numpy(self.objects.lookup_table())
        self._corners = box_corners(self.objects)

    @property
    def label(self) -> str:
        return f"PPN {self.ppn_config.name}"

    @property
    def config(self) -> dict[str, Any]:
        return dataclasses.asdict(self.ppn_config)

    @property
    def input_size(self) -> int:
        return self.ppn_config.input_size

    @cached_property
    def _loss_points(self) -> tuple[torch.Tensor, torch.Tensor]:
        return _class_tensors(self.objects, self.settings.loss_points, self.settings.seed, self.device)

    def targets(self, batch: Mapping[str, Any]) -> Any:
        cfg = self.ppn_config
        return build_ppn_targets(batch, self._table, len(self.objects), cfg.input_size, cfg.grid)

    def loss_terms(self, batch: Mapping[str, Any], targets: Any, step: StepInfo) -> dict[str, torch.Tensor]:
        """ppn_loss of the batch: {"total", "pose" (mm), "conf"}."""
        images = batch["image"].to(self.device, non_blocking=True)
        K = batch["K"].to(self.device)
        poses = decode_poses(self.model(images), K, self.input_size, self.stats.depth_ref, self.stats.focal_ref)
        points, symmetric = self._loss_points
        return ppn_loss(
            poses, targets, points, symmetric, self.loss_weights, late=step.late, mode=self.settings.pose_loss
        )

    def log_values(self, terms: Mapping[str, float]) -> dict[str, float]:
        return {"pose_mm": terms["pose"], "conf": terms["conf"]}

    @torch.no_grad()
    def predict(self, images: torch.Tensor, K: torch.Tensor) -> Prediction:
        """One PPN pass: each image's detections; `raw` is every cell's pose (PPNPoses, float32 on the CPU).

        Args:
            images: (B, 3, N, N) at the input size. K: (B, 3, 3) of the input.
        """
        size = images.shape[-1]
        out = self.model(images.to(self.device))
        poses = decode_poses(out, K.to(self.device), size, self.stats.depth_ref, self.stats.focal_ref)
        poses = PPNPoses(*(v.float().cpu() for v in (poses.conf, poses.R, poses.t, poses.centre)))
        return Prediction(detections=detect(poses, K, self._corners, self.conf_threshold), raw=poses)

    def predicted_classes(
        self, prediction: Prediction, index: int, K: torch.Tensor, translations: Sequence[np.ndarray]
    ) -> list[int] | None:
        return predicted_classes_at_centres(prediction.raw.conf[index], K, translations, self.input_size)

    def state_dict(self) -> dict[str, Any]:
        return self.model.state_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.model.load_state_dict(state)

    def load_weights(self, path: str | Path) -> str:
        return self.model.load_weights(path)


def _new_config(settings: Any, num_classes: int) -> dict[str, Any]:
    return dataclasses.asdict(ppn_config(settings.config, num_classes))


def _input_size(config: Mapping[str, Any]) -> int:
    return PPNConfig(**config).input_size


def _build(config: Mapping[str, Any], context: MethodContext) -> PPNMethod:
    return PPNMethod(PPNConfig(**config), context)


SPEC = MethodSpec(
    name="ppn",
    summary="train (or resume) a Pose Proposal Network",
    configs=tuple(PPN_CONFIGS),
    new_config=_new_config,
    input_size=_input_size,
    build=_build,
)
