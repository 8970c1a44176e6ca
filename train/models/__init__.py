"""Networks of the trainer: the Darknet-19 encoder and the Pose Proposal Network (PPN)."""

from __future__ import annotations

from train.models.darknet import (
    ConvBNLeaky,
    Darknet19Encoder,
    darknet_reorg,
    load_darknet_weights,
    save_darknet_weights,
    scale_channels,
)
from train.models.ppn import PPN, PPN_CONFIGS, PPNConfig, count_parameters, ppn_config

__all__ = [
    "PPN",
    "PPN_CONFIGS",
    "ConvBNLeaky",
    "Darknet19Encoder",
    "PPNConfig",
    "count_parameters",
    "darknet_reorg",
    "load_darknet_weights",
    "ppn_config",
    "save_darknet_weights",
    "scale_channels",
]
