"""The PPN's CPU configuration: a class-agnostic grid detector (stage 1) and a crop network (stage 2).

The method's PPN predicts everything per grid cell and per class: a rotation, a translation and a
confidence for each of C classes in each of S x S cells. From scratch on two CPU cores that layout
learned neither detection nor class (BENCHMARKS.md, "Learning run"): each class's outputs see a
C-th of the instances, and a toy's class and rotation must be read from the one stride-32 cell its
centre falls in. This configuration (ours; `--size cpu`, the default without a GPU) keeps the
method's two ideas, proposals on a grid and a pose per proposal, and splits the work:

- **Stage 1, `GridDetector`**: the Darknet-19 encoder (train.backbones.darknet) and one small decoder
  with four channels per cell, for any class: an objectness logit, the object centre's offset from
  the cell centre (two values, in cells) and the log of the apparent size (the projected model
  diameter f d / t_z, in input pixels, over `SIZE_REF_PX`).
- **Stage 2, `CropNet`**: a residual CNN (train.ppn.crop_rotation.CropRotationNet) on a crop around
  each proposal, of side train.ppn.crop_rotation.CROP_MARGIN x the apparent size, resampled to
  crop_size. It gives the class (logits), per class a rotation over anchors (the allocentric
  rotation, train.ppn.crop_rotation, scored as CropRotationHead scores it) and a translation residual
  in the CDPN manner: the centre's offset from the crop centre in crop sides (du, dv) and the log
  ratio of the apparent size to the crop's (dlog s).

The pose then follows from the class: t_z = f d_class / s, t_x and t_y from the centre and t_z
(Eq. 3.1). The losses and the training crops are train.ppn.two_stage's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from train.backbones.darknet import ConvBNLeaky, Darknet19Encoder, scale_channels
from train.ppn.crop_rotation import CropRotationHead

__all__ = [
    "GRID_CHANNELS",
    "ROTATION_OUTPUTS",
    "SIZE_REF_PX",
    "CropNet",
    "GridDetector",
    "TwoStageConfig",
    "TwoStagePPN",
]

SIZE_REF_PX = 64.0  # the apparent size the log-size channel's 0 stands for
# Objectness prior 0.01 (focal loss initialisation, Lin et al. 2017): the empty cells do not swamp
# the first steps.
OBJECTNESS_PRIOR = 0.01
GRID_CHANNELS = 4  # objectness logit, offset x, offset y (cells), log size
ROTATION_OUTPUTS = ("per_class", "shared")


@dataclass(frozen=True)
class TwoStageConfig:
    """The CPU configuration's architecture and training options (stored in run.json's method_config).

    Attributes:
        name: the size's name ("cpu").
        num_classes: C.
        input_size: the square input side, pixels, a multiple of 32 (grid S = input_size / 32).
        width, embed_dim: the encoder's channel multiplier and output channels.
        crop_size: stage 2's crop side, pixels (a multiple of 16).
        crop_width: CropRotationNet's channel width.
        anchors: rotation anchors per class (0: 4096 for one class, 1024 for several).
        rotation_output: "per_class" (a set of anchor logits per class) or "shared" (one set for
            every class, for classes whose model frames agree; train.ppn.crop_rotation.CropRotationHead).
        crops_per_step: stage 2's crops in each training step, drawn from the image pool.
        crop_roll_deg: each training crop is turned about its centre by a uniform angle within this
            many degrees, its rotation and residual targets with it (train.ppn.crop_spec.CropSpec; the
            view of a camera rolled about the ray, so the data's rotations stay uniform); 0: none.
        pool_images: how many recent training images the crop pool keeps.
        min_crop_visib: training crops are of instances at least this visible.
        own_crops_after: after this fraction of the planned steps, half the crops of the current
            batch sit at stage 1's own (detached) prediction instead of the jittered truth.
        rot_weight, class_weight, residual_weight: stage 2's loss weights (each term of order 1).
        detection_threshold: the objectness a cell needs to become a proposal.
        design: "two_stage", what tells this config from the method's PPN in a stored run.
    """

    name: str = "cpu"
    num_classes: int = 1
    input_size: int = 320
    width: float = 0.25
    embed_dim: int = 256
    crop_size: int = 32
    crop_width: int = 16
    anchors: int = 0
    rotation_output: str = "per_class"
    crops_per_step: int = 128
    crop_roll_deg: float = 0.0
    pool_images: int = 256
    min_crop_visib: float = 0.3
    own_crops_after: float = 0.1
    rot_weight: float = 0.25
    class_weight: float = 1.0
    residual_weight: float = 1.0
    detection_threshold: float = 0.2
    design: str = "two_stage"

    def __post_init__(self) -> None:
        where = f"two-stage PPN config {self.name!r}"
        checks = (
            ("num_classes", self.num_classes >= 1, "an int >= 1"),
            ("input_size", self.input_size >= 32 and self.input_size % 32 == 0, "a positive multiple of 32"),
            ("crop_size", self.crop_size >= 16 and self.crop_size % 16 == 0, "a multiple of 16 (e.g. 64)"),
            ("crop_width", self.crop_width >= 4, "an int >= 4"),
            ("anchors", self.anchors >= 0, "an int >= 0 (0: the default)"),
            ("crops_per_step", self.crops_per_step >= 1, "an int >= 1"),
            ("pool_images", self.pool_images >= 1, "an int >= 1"),
            ("embed_dim", self.embed_dim >= 8, "an int >= 8"),
        )
        for field, ok, what in checks:
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int) or not ok:
                raise ValueError(f"{where}: {field} must be {what}, got {value!r}")
        if (
            isinstance(self.crop_roll_deg, bool)
            or not isinstance(self.crop_roll_deg, int | float)
            or not (0 <= self.crop_roll_deg <= 180)
        ):
            raise ValueError(f"{where}: crop_roll_deg must be a number in [0, 180], got {self.crop_roll_deg!r}")
        for field in ("width", "rot_weight", "class_weight", "residual_weight"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{where}: {field} must be a number >= 0, got {value!r}")
        for field in ("min_crop_visib", "own_crops_after", "detection_threshold"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1:
                raise ValueError(f"{where}: {field} must be in [0, 1], got {value!r}")
        if self.rotation_output not in ROTATION_OUTPUTS:
            raise ValueError(
                f"{where}: rotation_output must be one of {ROTATION_OUTPUTS}, got {self.rotation_output!r}"
            )
        if self.design != "two_stage":
            raise ValueError(f"{where}: design must be 'two_stage', got {self.design!r}")

    @property
    def grid(self) -> int:
        """S, the side of stage 1's grid."""
        return self.input_size // 32

    @property
    def anchor_count(self) -> int:
        """The rotation anchors per class (`anchors`, or its default)."""
        if self.anchors:
            return self.anchors
        return 4096 if self.num_classes == 1 else 1024


class GridDetector(nn.Module):
    """Stage 1: (B, 3, N, N) images in [0, 1] -> (B, 4, S, S) per-cell outputs (module docstring)."""

    def __init__(self, width: float, embed_dim: int):
        super().__init__()
        self.encoder = Darknet19Encoder(width, embed_dim)
        hidden = scale_channels(512, width)
        self.decoder = nn.Sequential(
            ConvBNLeaky(embed_dim, hidden, 3),
            ConvBNLeaky(hidden, hidden // 2, 1),
            ConvBNLeaky(hidden // 2, hidden, 3),
            nn.Conv2d(hidden, GRID_CHANNELS, 1),
        )
        final = self.decoder[-1]
        nn.init.normal_(final.weight, std=1e-3)
        with torch.no_grad():
            final.bias.zero_()
            final.bias[0] = -math.log((1 - OBJECTNESS_PRIOR) / OBJECTNESS_PRIOR)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(images))


class CropNet(CropRotationHead):
    """Stage 2: (M, 3, s, s) crops -> class logits, per-class rotation-anchor logits, translation residual.

    A CropRotationHead (its anchors, soft rotation targets and decoding; its network's head gives the
    C * anchors rotation logits) with two more heads on the same pooled features: the class and the
    residual. Apart, so that the many rotation logits do not crowd the class in one hidden layer.

    Args:
        symmetries: per class its (S_k, 3, 3) model-frame symmetry rotations, identity first.
        size, width, anchors: the crop side, the network width, the anchors per class.
    """

    def __init__(self, symmetries: Sequence[Any], size: int, width: int, anchors: int, shared: bool = False):
        super().__init__(list(symmetries), size=size, width=width, anchors=anchors, shared=shared)
        self.anchor_count = anchors
        features = 16 * width
        self.class_head = _mlp(features, features, self.num_classes)
        self.residual_head = _mlp(features, features // 2, 3)

    def outputs(self, crops: torch.Tensor) -> dict[str, torch.Tensor]:
        """{"class_logits" (M, C), "rot_logits" (M, C, anchors), "residual" (M, 3): du, dv, dlog s}."""
        x = self.net.features(crops)
        return {
            "class_logits": self.class_head(x),
            "rot_logits": self.per_class_logits(self.net.head(x)),
            "residual": self.residual_head(x),
        }


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    """Linear, ReLU, Linear; the last layer starts near zero (uniform logits, no residual)."""
    mlp = nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, cout))
    nn.init.normal_(mlp[-1].weight, std=1e-3)
    nn.init.zeros_(mlp[-1].bias)
    return mlp


class TwoStagePPN(nn.Module):
    """Both stages in one module, so that one optimiser, one checkpoint and DDP see every parameter.

    Args:
        config: the architecture.
        symmetries: per class, as CropNet's.

    Attributes:
        detector: GridDetector. crop_net: CropNet.
    """

    def __init__(self, config: TwoStageConfig, symmetries: Sequence[Any]):
        super().__init__()
        if len(symmetries) != config.num_classes:
            raise ValueError(
                f"two-stage PPN: {config.num_classes} classes but symmetries for {len(symmetries)}; "
                "give one (S, 3, 3) entry per class"
            )
        self.config = config
        self.detector = GridDetector(config.width, config.embed_dim)
        self.crop_net = CropNet(
            symmetries, config.crop_size, config.crop_width, config.anchor_count, config.rotation_output == "shared"
        )

    def forward(self, images: torch.Tensor, crops: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """{"grid": (B, 4, S, S)} for the images, and CropNet.outputs of the crops when given.

        Raises:
            ValueError: images that are not (B, 3, N, N) at the config's input size.
        """
        n = self.config.input_size
        if images.ndim != 4 or tuple(images.shape[1:]) != (3, n, n):
            raise ValueError(
                f"two-stage PPN {self.config.name!r} expects images (B, 3, {n}, {n}), got {tuple(images.shape)}"
            )
        out = {"grid": self.detector(images)}
        if crops is not None:
            out.update(self.crop_net.outputs(crops))
        return out
