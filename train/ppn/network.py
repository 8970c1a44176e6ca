"""The Pose Proposal Network (method chapter 3, section 3.1 and 3.4.3 "PPN").

A Darknet-19 encoder (train.backbones.darknet) turns a square RGB image into an S x S grid
of d-dimensional features (S = input_size / 32); three parallel decoders (Fig. 3.2 B)
regress, per grid cell and object class, a rotation (block A), a translation (block B)
and a confidence (block C). The network returns raw outputs; turning them into poses
(sigmoid offsets, Eq. 3.1, quaternion normalisation or Gram-Schmidt) is the decoder's job
(train.ppn.decode).

The rotation output is the method's quaternion (`rotation="quat"`, 4 channels per class) or,
ours, the continuous 6D representation of Zhou et al. 2019 (`rotation="6d"`, 6 channels per class:
the first two columns of R; train.geometry.conversions.rotation_6d_to_rotation_matrix). Either way the final bias
starts at the identity rotation.

`rotation_head="crop"` (ours) adds a second rotation path, `crop_rotation`
(train.ppn.crop_rotation.CropRotationHead): a small CNN on a crop around each object that classifies
its rotation over anchors spread on SO(3). The grid's
rotation output stays (its loss keeps shaping the encoder); the method takes the crop head's
rotation for detections (train.ppn.method).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from train.backbones.darknet import ConvBNLeaky, Darknet19Encoder, load_darknet_weights, scale_channels
from train.backbones.weights import load_state_dict_file
from train.ppn.crop_rotation import CropRotationHead

__all__ = [
    "CROP_SCHEDULES",
    "PPN",
    "PPN_CONFIGS",
    "ROTATIONS",
    "ROTATION_HEADS",
    "PPNConfig",
    "count_parameters",
    "ppn_config",
]

# Initial confidence logit: sigmoid(-4) ~ 0.018, a low prior so that the many empty
# cells do not swamp the first steps with false positives (cf. 3.4.3, lambda = 5 / 0.5).
CONF_INIT_BIAS = -4.0
FINAL_INIT_STD = 1e-3

# (out_channels at decoder_width 1, kernel) of the ConvBNLeaky layers before each
# decoder's final 1x1 conv: 7 + 1 = 8 layers for rotation and translation, 6 + 1 = 7 for confidence.
_POSE_DECODER = ((1024, 3), (512, 1), (512, 3), (256, 1), (256, 3), (128, 1), (128, 3))
_CONF_DECODER = ((1024, 3), (512, 1), (512, 3), (256, 1), (256, 3), (128, 1))

ROTATION_HEADS = ("grid", "crop")
CROP_SCHEDULES = ("constant", "run")

# Rotation representations: per class, the output key, its channels and the identity's raw value.
ROTATIONS: dict[str, tuple[str, tuple[float, ...]]] = {
    "quat": ("quat", (1.0, 0.0, 0.0, 0.0)),  # (w, x, y, z)
    "6d": ("rot6d", (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)),  # first column, second column of R = I
}


@dataclass(frozen=True)
class PPNConfig:
    """The PPN architecture.

    Attributes:
        name: a label ("full", "tiny", ...) used in messages.
        input_size: the square input side in pixels, a multiple of 32.
        width: the encoder's channel multiplier (1.0 = Darknet-19).
        embed_dim: d, the channels of the encoder's feature grid.
        decoder_width: the decoders' channel multiplier (1.0 = 1024 down to 128).
        num_classes: C, the number of object classes (BOP obj_ids 1..C).
        rotation: the rotation output, "quat" (the method's quaternion) or "6d" (Zhou et al. 2019).
        rotation_head: where detections take their rotation from: "grid" (the method's: the
            grid cell's rotation output) or "crop" (ours: CropRotationHead on object crops).
        crop_size: the crop head's input side in pixels.
        crop_schedule: the crop head's learning rate: "constant" (the run's base rate throughout,
            ours: the head only starts to learn after some hundred steps, and a decayed rate then
            stalls it) or "run" (the run's cosine schedule, as before this key existed).
    """

    name: str
    input_size: int
    width: float
    embed_dim: int
    decoder_width: float
    num_classes: int = 1
    rotation: str = "quat"
    rotation_head: str = "grid"
    crop_size: int = 64
    crop_schedule: str = "run"

    def __post_init__(self) -> None:
        where = f"PPNConfig {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"PPNConfig: name must be a non-empty string, got {self.name!r}")
        if not _is_int(self.input_size) or self.input_size < 32 or self.input_size % 32:
            raise ValueError(
                f"{where}: input_size must be a positive multiple of 32 (e.g. 416), got {self.input_size!r}"
            )
        for field in ("width", "decoder_width"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{where}: {field} must be a positive number (1.0 = full width), got {value!r}")
        if not _is_int(self.embed_dim) or self.embed_dim < 1:
            raise ValueError(
                f"{where}: embed_dim must be a positive int (the paper's d = 1024), got {self.embed_dim!r}"
            )
        if not _is_int(self.num_classes) or self.num_classes < 1:
            raise ValueError(f"{where}: num_classes must be an int >= 1, got {self.num_classes!r}")
        if self.rotation not in ROTATIONS:
            raise ValueError(f"{where}: rotation must be one of {sorted(ROTATIONS)}, got {self.rotation!r}")
        if self.rotation_head not in ROTATION_HEADS:
            raise ValueError(
                f"{where}: rotation_head must be one of {list(ROTATION_HEADS)}, got {self.rotation_head!r}"
            )
        if not _is_int(self.crop_size) or self.crop_size < 16 or self.crop_size % 16:
            raise ValueError(f"{where}: crop_size must be a multiple of 16 (e.g. 64), got {self.crop_size!r}")
        if self.crop_schedule not in CROP_SCHEDULES:
            raise ValueError(
                f"{where}: crop_schedule must be one of {list(CROP_SCHEDULES)}, got {self.crop_schedule!r}"
            )

    @property
    def grid(self) -> int:
        """S, the side of the output grid (input_size / 32)."""
        return self.input_size // 32


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


PPN_CONFIGS: dict[str, PPNConfig] = {
    # The paper's network (3.4.3): 416x416 input, S = 13, d = 1024.
    "full": PPNConfig("full", 416, 1.0, 1024, 1.0),
    # A narrow one for CPU runs and tests: S = 10, d = 256, about 1/16 of the parameters.
    "tiny": PPNConfig("tiny", 320, 0.25, 256, 0.25),
}


def ppn_config(name: str, num_classes: int) -> PPNConfig:
    """The named architecture from PPN_CONFIGS for `num_classes` classes.

    Raises:
        ValueError: unknown name (the message lists the known ones) or bad num_classes.
    """
    if name not in PPN_CONFIGS:
        raise ValueError(f"unknown PPN config {name!r}; expected one of {sorted(PPN_CONFIGS)}")
    return replace(PPN_CONFIGS[name], num_classes=num_classes)


def _decoder(in_ch: int, layers: tuple[tuple[int, int], ...], width: float, out_ch: int) -> nn.Sequential:
    """ConvBNLeaky layers with scaled channels, then a plain 1x1 conv (with bias) to out_ch."""
    modules: list[nn.Module] = []
    for channels, kernel in layers:
        modules.append(ConvBNLeaky(in_ch, scale_channels(channels, width), kernel))
        in_ch = scale_channels(channels, width)
    final = nn.Conv2d(in_ch, out_ch, 1)
    nn.init.normal_(final.weight, std=FINAL_INIT_STD)
    nn.init.zeros_(final.bias)
    modules.append(final)
    return nn.Sequential(*modules)


class PPN(nn.Module):
    """Pose Proposal Network: Darknet-19 encoder + rotation, translation and confidence decoders.

    Args:
        config: the architecture (PPN_CONFIGS or ppn_config).
        rotation_symmetries: with config.rotation_head "crop", per class its (S, 3, 3) model-frame
            symmetry rotations, identity first (the models_info ones), for the crop head's targets.

    Raises:
        ValueError: rotation_head "crop" without one entry per class.

    Attributes:
        encoder: Darknet19Encoder(config.width, config.embed_dim).
        rotation: block A, 8 conv layers to C * 4 channels (C * 6 for the 6D output).
        translation: block B, 8 conv layers to C * 3 channels.
        confidence: block C, 7 conv layers to C channels.
        crop_rotation: the CropRotationHead (rotation_head "crop"), else None.
    """

    def __init__(self, config: PPNConfig, rotation_symmetries: Sequence[Any] | None = None) -> None:
        super().__init__()
        self.config = config
        c, d, w = config.num_classes, config.embed_dim, config.decoder_width
        self.encoder = Darknet19Encoder(config.width, config.embed_dim)
        self._rotation_key, identity = ROTATIONS[config.rotation]
        self._identity = identity
        self.rotation = _decoder(d, _POSE_DECODER, w, len(identity) * c)
        self.translation = _decoder(d, _POSE_DECODER, w, 3 * c)
        self.confidence = _decoder(d, _CONF_DECODER, w, c)
        with torch.no_grad():
            # Identity rotation per class; translation 0; low confidence.
            self.rotation[-1].bias.copy_(torch.tensor(identity).repeat(c))
            self.confidence[-1].bias.fill_(CONF_INIT_BIAS)
        self.crop_rotation: CropRotationHead | None = None
        if config.rotation_head == "crop":
            if rotation_symmetries is None or len(rotation_symmetries) != c:
                got = None if rotation_symmetries is None else len(rotation_symmetries)
                raise ValueError(
                    f"PPN config {config.name!r}: rotation_head 'crop' needs the symmetries of each of the {c} "
                    f"classes, got {got}"
                )
            self.crop_rotation = CropRotationHead(list(rotation_symmetries), size=config.crop_size)

    def forward(
        self,
        images: torch.Tensor,
        crops: torch.Tensor | None = None,
        crop_classes: torch.Tensor | None = None,
        rotation: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Raw per-cell, per-class outputs for a batch of images (and the crop head's, given crops).

        Args:
            images: (B, 3, N, N) float RGB in [0, 1], N = config.input_size.
            crops, crop_classes: with rotation_head "crop", (M, 3, s, s) instance crops and their (M,)
                class indices (train.ppn.crop_rotation.crop_instances); the result then also has
                "crop_logits" (M, anchors). In the forward pass so that DistributedDataParallel
                sees the crop head's parameters used.
            rotation: False skips block A (the grid rotation decoder): its output is then the identity
                rotation's raw value in every cell, a constant without gradient. For a training whose
                loss gives the grid rotation weight 0 (train.ppn.method), where running it is wasted.

        Returns:
            A dict with, for C classes and S = config.grid:
                "quat": (B, C, 4, S, S) quaternion (w, x, y, z), not normalised (rotation "quat"), or
                "rot6d": (B, C, 6, S, S) two 3-vectors, the 6D rotation (rotation "6d").
                "offset": (B, C, 2, S, S) centre-offset logits (x then y); the centre in
                    grid cells is sigmoid(offset) + (column, row) of the cell (Eq. 3.1's c).
                "depth": (B, C, S, S) the raw depth (t_z) output.
                "conf": (B, C, S, S) confidence logits (sigmoid gives the probability that
                    the class's object centre lies in the cell).

        Raises:
            ValueError: images is not (B, 3, N, N) with N = config.input_size.
        """
        n = self.config.input_size
        if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] != n or images.shape[3] != n:
            raise ValueError(
                f"PPN config {self.config.name!r} expects images (B, 3, {n}, {n}), got shape {tuple(images.shape)}; "
                f"resize the images to {n}x{n} or pick the --config made for this size"
            )
        features = self.encoder(images)
        b, c, s = images.shape[0], self.config.num_classes, self.config.grid
        translation = self.translation(features).view(b, c, 3, s, s)
        if rotation:
            raw_rotation = self.rotation(features).view(b, c, -1, s, s)
        else:
            identity = torch.tensor(self._identity, dtype=features.dtype, device=features.device)
            raw_rotation = identity.view(1, 1, -1, 1, 1).expand(b, c, -1, s, s)
        out = {
            self._rotation_key: raw_rotation,
            "offset": translation[:, :, :2],
            "depth": translation[:, :, 2],
            "conf": self.confidence(features).view(b, c, s, s),
        }
        if crops is not None:
            if self.crop_rotation is None:
                raise ValueError(
                    f"PPN config {self.config.name!r} has no crop head (rotation_head 'grid'); pass no crops"
                )
            out["crop_logits"] = self.crop_rotation(crops, crop_classes)
        return out

    def load_weights(self, path: str | Path) -> str:
        """Load a local weight file; nothing is ever downloaded.

        A `.weights` file is Darknet's format and fills the encoder only (load_darknet_weights);
        anything else is a PyTorch file (torch.load, weights_only) holding a state dict of the
        whole PPN, bare or under a "model" or "state_dict" key, loaded strictly (train.backbones.weights).

        Args:
            path: the weight file.

        Returns:
            A one-line description of what was loaded, for the log.

        Raises:
            FileNotFoundError: no such file.
            ValueError: a damaged Darknet file (load_darknet_weights); for a PyTorch file a
                train.backbones.weights.WeightFileError (a ValueError): truncated or not a PyTorch file,
                or tensors that do not match this architecture (the message lists missing, unexpected
                and wrong-shape keys and names --config).
        """
        path = Path(path)
        if path.suffix.lower() == ".weights":
            count = load_darknet_weights(self.encoder, path)
            return f"loaded {count} Darknet conv layers into the encoder from {path}"
        label = (
            f"PPN config {self.config.name!r} (num_classes={self.config.num_classes}, "
            f"rotation={self.config.rotation!r}, rotation_head={self.config.rotation_head!r})"
        )
        return load_state_dict_file(
            self,
            path,
            label=label,
            fix="It was probably trained with a different --config, --rotation, --rotation-head or number of "
            "classes; pass the same ones",
            not_weights_hint="give a state dict saved with torch.save, or a Darknet file named *.weights",
        )


def count_parameters(model: nn.Module) -> int:
    """The number of parameter values (not buffers) in the model."""
    return sum(p.numel() for p in model.parameters())
