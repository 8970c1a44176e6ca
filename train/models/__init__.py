"""Networks of the trainer: the Darknet-19 encoder and the Pose Proposal Network (PPN), and the
refinement network MARN with its ResNet-18 and FlowNetS parts."""

from __future__ import annotations

from train.models.darknet import (
    ConvBNLeaky,
    Darknet19Encoder,
    darknet_reorg,
    load_darknet_weights,
    save_darknet_weights,
    scale_channels,
)
from train.models.flownet import FlowNetS, load_flownets_weights
from train.models.marn import MARN, MARN_CONFIGS, MARNConfig, marn_config, orthogonality_loss
from train.models.ppn import PPN, PPN_CONFIGS, PPNConfig, count_parameters, ppn_config
from train.models.resnet import ResNet18, load_resnet18_weights

__all__ = [
    "MARN",
    "MARN_CONFIGS",
    "PPN",
    "PPN_CONFIGS",
    "ConvBNLeaky",
    "Darknet19Encoder",
    "FlowNetS",
    "MARNConfig",
    "PPNConfig",
    "ResNet18",
    "count_parameters",
    "darknet_reorg",
    "load_darknet_weights",
    "load_flownets_weights",
    "load_resnet18_weights",
    "marn_config",
    "orthogonality_loss",
    "ppn_config",
    "save_darknet_weights",
    "scale_channels",
]
