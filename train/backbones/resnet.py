"""ResNet-18 (He et al., "Deep Residual Learning for Image Recognition", CVPR 2016), written out by hand.

MARN's visual feature embedding network (train.marn.network) uses it as its encoder (method 3.4.3:
"a Resnet18 encoder pre-trained on ImageNet"). The module and parameter names follow
torchvision's `resnet18` exactly, so a torchvision ImageNet state dict loads with
`load_resnet18_weights`; torchvision itself is not imported (and nothing is downloaded):

    name      layer                                   out (width=1)  stride
    conv1     7x7/2 conv, bn1, relu                   64             2
    maxpool   3x3/2 max-pool                          64             4
    layer1    2 BasicBlocks                           64             4
    layer2    2 BasicBlocks (first one 3x3/2)         128            8
    layer3    2 BasicBlocks (first one 3x3/2)         256            16
    layer4    2 BasicBlocks (first one 3x3/2)         512            32
    avgpool   global average pool                     512            -
    fc        linear to num_classes (1000 for ImageNet)

With width=1 and num_classes=1000 this is torchvision's resnet18: 11,689,512 parameters, of
which the fc holds 513,000. `num_classes=None` leaves out avgpool and fc (an encoder).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

from train.backbones.darknet import scale_channels
from train.backbones.weights import load_state_dict_file

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "RESNET18_CHANNELS",
    "BasicBlock",
    "ResNet18",
    "load_resnet18_weights",
]

# The input normalisation of torchvision's ImageNet weights, for RGB in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
RESNET18_CHANNELS = (64, 128, 256, 512)  # layer1..layer4 at width 1
BLOCKS_PER_LAYER = 2
IMAGENET_CLASSES = 1000


class BasicBlock(nn.Module):
    """ResNet's two-conv residual block: relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x)).

    The shortcut is the identity, or `downsample` (1x1 conv with the block's stride + BN) where
    the stride or the channel count changes, as in torchvision.

    Args:
        in_ch: input channels.
        out_ch: output channels.
        stride: the stride of conv1 (and of the downsample), 1 or 2.
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_ch, H, W) -> (B, out_ch, H / stride, W / stride)."""
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet-18 in torchvision's layout (module docstring lists the layers).

    Args:
        width: multiplies every channel count (rounded to a multiple of 8, at least 8); 1.0 is
            ResNet-18, 0.25 a small one for CPU runs.
        num_classes: the classifier's outputs (1000 = ImageNet), or None for an encoder without
            avgpool and fc.

    Raises:
        ValueError: width is not a positive number, or num_classes is not a positive int or None.

    Input: (B, 3, H, W) float RGB normalised with IMAGENET_MEAN / IMAGENET_STD. `features`
    gives layer4's (B, channels[-1], H / 32, W / 32); `forward` the logits (B, num_classes),
    or the features when num_classes is None.
    """

    stride = 32

    def __init__(self, width: float = 1.0, num_classes: int | None = IMAGENET_CLASSES) -> None:
        super().__init__()
        if num_classes is not None and (
            isinstance(num_classes, bool) or not isinstance(num_classes, int) or num_classes < 1
        ):
            raise ValueError(f"num_classes must be a positive int or None (no classifier), got {num_classes!r}")
        if isinstance(width, bool) or not isinstance(width, int | float) or not math.isfinite(width) or width <= 0:
            raise ValueError(f"width must be a positive number (1.0 = ResNet-18's channel counts), got {width!r}")
        self.width = float(width)
        self.channels = tuple(scale_channels(c, width) for c in RESNET18_CHANNELS)
        stem = self.channels[0]
        self.conv1 = nn.Conv2d(3, stem, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_ch = stem
        for index, out_ch in enumerate(self.channels, start=1):
            stride = 1 if index == 1 else 2
            blocks = [BasicBlock(in_ch, out_ch, stride)]
            blocks += [BasicBlock(out_ch, out_ch) for _ in range(BLOCKS_PER_LAYER - 1)]
            setattr(self, f"layer{index}", nn.Sequential(*blocks))
            in_ch = out_ch
        self.avgpool: nn.AdaptiveAvgPool2d | None = None
        self.fc: nn.Linear | None = None
        if num_classes is not None:
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(in_ch, num_classes)
        # torchvision's initialisation.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> layer4's (B, channels[-1], ceil(H / 32), ceil(W / 32)).

        Raises:
            ValueError: the input is not (B, 3, H, W).
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"ResNet18 expects images (B, 3, H, W), got shape {tuple(images.shape)}")
        x = self.maxpool(self.relu(self.bn1(self.conv1(images))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> logits (B, num_classes), or layer4's features without a classifier."""
        x = self.features(images)
        if self.fc is None:
            return x
        return self.fc(torch.flatten(self.avgpool(x), 1))


def load_resnet18_weights(model: ResNet18, path: str | Path) -> str:
    """Load a local torchvision-layout ResNet-18 state dict (e.g. torchvision's ImageNet file) strictly.

    A model without a classifier (num_classes=None) skips the file's fc.* tensors: an ImageNet
    checkpoint fills the encoder. Otherwise see `load_state_dict_file`.

    Args:
        model: the ResNet18 to fill.
        path: the .pth file, a state dict saved with torch.save (torch.load with weights_only=True).

    Returns:
        A one-line description of what was loaded, for the log.

    Raises:
        FileNotFoundError: no such file.
        train.backbones.weights.WeightFileError (a ValueError): truncated or not a PyTorch file, pickled
            objects weights_only refuses, or keys/shapes that do not match (listed in the message).
    """
    head = "no classifier" if model.fc is None else f"{model.fc.out_features} classes"
    label = f"ResNet18 (width={model.width:g}, {head})"

    def is_classifier(key: str) -> bool:
        return model.fc is None and key.startswith("fc.")

    return load_state_dict_file(
        model,
        path,
        label=label,
        fix="Give a ResNet-18 state dict in torchvision's layout made for this width (ImageNet weights need width 1)",
        ignore=is_classifier,
    )
