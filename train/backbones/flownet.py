"""FlowNetSimple (Dosovitskiy et al., "FlowNet: Learning Optical Flow with Convolutional Networks", ICCV 2015).

MARN's flow estimation network (train.marn.network, method 3.2.2 and 3.4.3). The layers and
their names follow FlowNetPytorch's `FlowNetS` (without batch norm), so its pretrained state
dict loads with `load_flownets_weights`:

    encoder   conv       out (width=1)  stride       decoder        out   at stride
    conv1     7x7/2      64             2            predict_flow6  2     64
    conv2     5x5/2      128            4            deconv5        512   32
    conv3     5x5/2      256            8            predict_flow5  2     32
    conv3_1   3x3        256            8            deconv4        256   16
    conv4     3x3/2      512            16           predict_flow4  2     16
    conv4_1   3x3        512            16           deconv3        128   8
    conv5     3x3/2      512            32           predict_flow3  2     8
    conv5_1   3x3        512            32           deconv2        64    4
    conv6     3x3/2      1024           64           predict_flow2  2     4
    conv6_1   3x3        1024           64

Every conv and deconv (4x4/2 transposed conv) is followed by LeakyReLU(0.1). At each scale the
decoder concatenates the encoder's features, the deconv's output and the coarser flow
upsampled by `upsampled_flowK_to_J` (a 4x4/2 transposed conv, 2 -> 2 channels), and predicts a
flow from that (3x3 conv, no activation). flow2 (1/4 resolution) is the network's output; as
in FlowNetPytorch's inference it is upsampled bilinearly to the input size and multiplied by
FLOW_DIV (the pretrained network regresses flow / 20), giving pixels of the input.

Flow convention: the input is (first, second) stacked on channels; flow[:, :, y, x] = (dx, dy)
such that first(x, y) ~ second(x + dx, y + dy), so `second` sampled at (x, y) + flow (a
backward warp) lines up with `first`.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from train.backbones.darknet import scale_channels
from train.backbones.weights import load_state_dict_file

__all__ = ["FLOWNET_MEAN", "FLOW_DIV", "FlowNetS", "load_flownets_weights"]

LEAKY_SLOPE = 0.1
# FlowNetPytorch trains on flow / 20 (its `div_flow`); the output is multiplied back.
FLOW_DIV = 20.0
# FlowNetPytorch's input normalisation: RGB in [0, 1] minus this mean, std 1, for both images.
FLOWNET_MEAN = (0.45, 0.432, 0.411)
FLOW_CHANNELS = 2
STRIDE = 64  # conv6's stride: the input side must divide by it

# (name, out_channels at width 1, kernel, stride) in FlowNetS order.
_ENCODER = (
    ("conv1", 64, 7, 2),
    ("conv2", 128, 5, 2),
    ("conv3", 256, 5, 2),
    ("conv3_1", 256, 3, 1),
    ("conv4", 512, 3, 2),
    ("conv4_1", 512, 3, 1),
    ("conv5", 512, 3, 2),
    ("conv5_1", 512, 3, 1),
    ("conv6", 1024, 3, 2),
    ("conv6_1", 1024, 3, 1),
)
# (scale, deconv out_channels at width 1, the encoder layer whose features it joins).
_DECODER = ((5, 512, "conv5_1"), (4, 256, "conv4_1"), (3, 128, "conv3_1"), (2, 64, "conv2"))
# FlowNetPytorch's initialisation: kaiming_normal_(weight, a=0.1), zero bias.
_INIT_SLOPE = 0.1


def _conv(in_ch: int, out_ch: int, kernel: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=(kernel - 1) // 2, bias=True),
        nn.LeakyReLU(LEAKY_SLOPE, inplace=True),
    )


def _deconv(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose2d(in_ch, out_ch, 4, stride=2, padding=1, bias=False),
        nn.LeakyReLU(LEAKY_SLOPE, inplace=True),
    )


def _predict_flow(in_ch: int) -> nn.Conv2d:
    return nn.Conv2d(in_ch, FLOW_CHANNELS, 3, stride=1, padding=1, bias=False)


def _upsample_flow() -> nn.ConvTranspose2d:
    return nn.ConvTranspose2d(FLOW_CHANNELS, FLOW_CHANNELS, 4, stride=2, padding=1, bias=False)


class FlowNetS(nn.Module):
    """FlowNetSimple: stacked image pair -> dense optical flow at the input resolution.

    Args:
        width: multiplies every channel count but the flows' 2 (rounded to a multiple of 8, at
            least 8); 1.0 is FlowNetS, 0.125 a small one for CPU runs.

    Raises:
        ValueError: width is not a positive number.

    Attributes:
        channels: out channels per encoder layer name (conv1 .. conv6_1).
    """

    stride = STRIDE

    def __init__(self, width: float = 1.0) -> None:
        super().__init__()
        if isinstance(width, bool) or not isinstance(width, int | float) or not math.isfinite(width) or width <= 0:
            raise ValueError(f"width must be a positive number (1.0 = FlowNetS's channel counts), got {width!r}")
        self.width = float(width)
        self.channels: dict[str, int] = {}
        in_ch = 2 * 3
        for name, out, kernel, stride in _ENCODER:
            out = scale_channels(out, width)
            setattr(self, name, _conv(in_ch, out, kernel, stride))
            self.channels[name] = out
            in_ch = out
        self.predict_flow6 = _predict_flow(in_ch)
        for scale, out, skip in _DECODER:
            out = scale_channels(out, width)
            setattr(self, f"deconv{scale}", _deconv(in_ch, out))
            setattr(self, f"upsampled_flow{scale + 1}_to_{scale}", _upsample_flow())
            in_ch = self.channels[skip] + out + FLOW_CHANNELS
            setattr(self, f"predict_flow{scale}", _predict_flow(in_ch))
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.ConvTranspose2d):
                nn.init.kaiming_normal_(m.weight, a=_INIT_SLOPE)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        """The flow from the first image of a pair to the second (module docstring: convention).

        Args:
            pair: (B, 6, H, W), the two RGB images stacked on channels (first, then second), each
                normalised as FlowNetPytorch's input (RGB in [0, 1] minus FLOWNET_MEAN); H and W
                multiples of 64.

        Returns:
            (B, 2, H, W) flow (dx, dy) in pixels of the input.

        Raises:
            ValueError: pair is not (B, 6, H, W) with H and W multiples of 64.
        """
        if pair.ndim != 4 or pair.shape[1] != 6:
            raise ValueError(f"FlowNetS expects an image pair stacked as (B, 6, H, W), got shape {tuple(pair.shape)}")
        h, w = pair.shape[-2:]
        if h % STRIDE or w % STRIDE:
            raise ValueError(
                f"FlowNetS needs H and W to be multiples of {STRIDE} (conv6's stride), got shape {tuple(pair.shape)}"
            )
        features: dict[str, torch.Tensor] = {}
        x = pair
        for name, *_ in _ENCODER:
            x = getattr(self, name)(x)
            features[name] = x
        flow = self.predict_flow6(x)
        for scale, _, skip in _DECODER:
            x = torch.cat(
                [
                    features[skip],
                    getattr(self, f"deconv{scale}")(x),
                    getattr(self, f"upsampled_flow{scale + 1}_to_{scale}")(flow),
                ],
                dim=1,
            )
            flow = getattr(self, f"predict_flow{scale}")(x)
        return FLOW_DIV * F.interpolate(flow, size=(h, w), mode="bilinear", align_corners=False)


def load_flownets_weights(model: FlowNetS, path: str | Path) -> str:
    """Load a local FlowNetS state dict (FlowNetPytorch's layout, no batch norm) strictly.

    FlowNetPytorch's checkpoints (flownets_EPE1.951.pth.tar) hold {"arch", "div_flow",
    "state_dict"}; a bare state dict loads too (torch.load with weights_only=True).

    Args:
        model: the FlowNetS to fill.
        path: the checkpoint.

    Returns:
        A one-line description of what was loaded, for the log.

    Raises:
        FileNotFoundError: no such file.
        train.backbones.weights.WeightFileError (a ValueError): truncated or not a PyTorch file, pickled
            objects weights_only refuses, or keys/shapes that do not match (listed in the message);
            a FlowNetS with batch norm ("flownets_bn") has extra keys and is rejected.
    """
    return load_state_dict_file(
        model,
        path,
        label=f"FlowNetS (width={model.width:g})",
        fix="Give a FlowNetS state dict without batch norm (FlowNetPytorch 'flownets') made for this width "
        "(pretrained weights need width 1)",
    )
