"""Darknet-19 encoder of YOLOv2 with the passthrough layer, and Darknet .weights I/O.

The layers follow pjreddie/darknet's cfg/yolov2.cfg in file order, so the Darknet binary
weight files (darknet19_448.conv.23, yolov2.weights) load layer by layer:

    #   cfg layer  conv            out (width=1)  stride
    1   0          3x3             32             1
        1          maxpool 2x2                    2
    2   2          3x3             64             2
        3          maxpool 2x2                    4
    3-5 4-6        3x3, 1x1, 3x3   128, 64, 128   4
        7          maxpool 2x2                    8
    6-8 8-10       3x3, 1x1, 3x3   256, 128, 256  8
        11         maxpool 2x2                    16
    9-13 12-16     3x3/1x1 x5      512 .. 512     16   <- passthrough source
        17         maxpool 2x2                    32
    14-18 18-22    3x3/1x1 x5      1024 .. 1024   32   (end of darknet19_448.conv.23)
    19-20 23-24    3x3, 3x3        1024, 1024     32
        25         route 16
    21  26         1x1             64             16   (passthrough)
        27         reorg /2        256            32
        28         route 27 24     256 + 1024     32
    22  29         3x3             embed_dim      32
        30         (YOLOv2's detection conv, not part of the encoder)

No pretrained weights ship with synthgen and nothing is downloaded: a user who has a
Darknet file passes it explicitly (docs/architecture.md, "Trainer").
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from synthgen.core.files import atomic_open

__all__ = [
    "ConvBNLeaky",
    "Darknet19Encoder",
    "darknet_reorg",
    "load_darknet_weights",
    "save_darknet_weights",
    "scale_channels",
]

LEAKY_SLOPE = 0.1  # Darknet's "leaky" activation


def scale_channels(channels: int, width: float) -> int:
    """`channels * width` rounded to the nearest multiple of 8, at least 8.

    Raises:
        ValueError: width is not a positive finite number.
    """
    if not (isinstance(width, int | float) and math.isfinite(width) and width > 0):
        raise ValueError(f"width must be a positive number (1.0 = Darknet's channel counts), got {width!r}")
    return max(8, int(channels * width / 8 + 0.5) * 8)


class ConvBNLeaky(nn.Module):
    """Darknet's convolutional layer with batch_normalize=1 and activation=leaky.

    Conv2d (no bias, stride 1, "same" padding k // 2) -> BatchNorm2d -> LeakyReLU(0.1).
    The conv weight is Kaiming-normal initialised for the leaky slope.

    Args:
        in_ch: input channels.
        out_ch: output channels.
        kernel: square kernel size (1 or 3 in Darknet-19).
    """

    def __init__(self, in_ch: int, out_ch: int, kernel: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, kernel, stride=1, padding=kernel // 2, bias=False)
        self.bn = nn.BatchNorm2d(out_ch)
        self.act = nn.LeakyReLU(LEAKY_SLOPE, inplace=True)
        nn.init.kaiming_normal_(self.conv.weight, a=LEAKY_SLOPE, mode="fan_in", nonlinearity="leaky_relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_ch, H, W) -> (B, out_ch, H, W)."""
        return self.act(self.bn(self.conv(x)))


def darknet_reorg(x: torch.Tensor, stride: int = 2) -> torch.Tensor:
    """Darknet's reorg layer: (B, C, H, W) -> (B, C * stride**2, H / stride, W / stride).

    This is pjreddie/darknet's `reorg_cpu(..., forward=0, ...)` exactly, not a plain
    space-to-depth: Darknet reads the input buffer as (C / s^2, H s, W s), gathers each
    s x s block into channels and writes the result as (C, H, W), which the next layer
    reads as (C s^2, H / s, W / s). Every input value still appears once; the order is
    kept so that yolov2.weights' last conv sees the channels it was trained on.

    Args:
        x: (B, C, H, W) with C divisible by stride**2 and H, W divisible by stride.
        stride: the block size (2 in YOLOv2).

    Raises:
        ValueError: the shape does not divide by the stride.
    """
    b, c, h, w = x.shape
    s = stride
    if c % (s * s) or h % s or w % s:
        raise ValueError(f"reorg /{s} needs C % {s * s} == 0 and H, W % {s} == 0, got shape {tuple(x.shape)}")
    out_c = c // (s * s)
    # y[b, c2, j*s + oy, i*s + ox] goes to out[b, (oy*s + ox)*out_c + c2, j, i] (out as (C, H, W)).
    y = x.reshape(b, out_c, h, s, w, s).permute(0, 3, 5, 1, 2, 4)
    return y.reshape(b, c, h, w).reshape(b, c * s * s, h // s, w // s)


def _conv_stack(specs: list, in_ch: int, ch) -> tuple[nn.Sequential, int]:
    """ConvBNLeaky layers for (out_channels, kernel) specs and 2x2 max-pools for "M"; (stack, out channels)."""
    layers: list[nn.Module] = []
    for spec in specs:
        if spec == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers.append(ConvBNLeaky(in_ch, ch(spec[0]), spec[1]))
            in_ch = ch(spec[0])
    return nn.Sequential(*layers), in_ch


class Darknet19Encoder(nn.Module):
    """YOLOv2's Darknet-19 backbone with the passthrough layer (module docstring lists the layers).

    With width=1.0 and embed_dim=1024 this is YOLOv2 (cfg/yolov2.cfg) without its
    detection conv: 22 conv layers + 5 max-pools (YOLOv2's 23 convs minus the last one,
    which predicts boxes and is replaced by the PPN decoders).

    Args:
        width: multiplies every channel count (rounded to a multiple of 8, at least 8);
            1.0 is Darknet's network, 0.25 a "tiny" one.
        embed_dim: d, the channels of the output features (the last conv's output).

    Input: (B, 3, H, W) float RGB in [0, 1] (Darknet's input convention), H and W
    multiples of 32. Output: (B, embed_dim, H / 32, W / 32).
    """

    stride = 32

    def __init__(self, width: float = 1.0, embed_dim: int = 1024) -> None:
        super().__init__()
        if isinstance(embed_dim, bool) or not isinstance(embed_dim, int) or embed_dim < 1:
            raise ValueError(f"embed_dim must be a positive int, got {embed_dim!r}")
        self.width = float(width)
        self.embed_dim = embed_dim

        def ch(n: int) -> int:
            return scale_channels(n, width)

        # (out_channels, kernel) per conv, "M" per 2x2 max-pool, in yolov2.cfg order.
        to_stride16 = [(32, 3), "M", (64, 3), "M", (128, 3), (64, 1), (128, 3), "M"]
        to_stride16 += [(256, 3), (128, 1), (256, 3), "M"]
        to_stride16 += [(512, 3), (256, 1), (512, 3), (256, 1), (512, 3)]
        to_stride32 = ["M", (1024, 3), (512, 1), (1024, 3), (512, 1), (1024, 3), (1024, 3), (1024, 3)]

        self.stride16, passthrough_in = _conv_stack(to_stride16, 3, ch)
        self.stride32, in_ch = _conv_stack(to_stride32, passthrough_in, ch)

        self.passthrough = ConvBNLeaky(passthrough_in, ch(64), 1)
        # route 27 24: the reorganised passthrough comes first, then the main branch.
        self.head = ConvBNLeaky(4 * ch(64) + in_ch, embed_dim, 3)

    def conv_layers(self) -> list[ConvBNLeaky]:
        """The conv layers in Darknet file order (yolov2.cfg order): 22 at any width."""
        main = [m for m in (*self.stride16, *self.stride32) if isinstance(m, ConvBNLeaky)]
        return [*main, self.passthrough, self.head]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) float in [0, 1] -> (B, embed_dim, H / 32, W / 32).

        Raises:
            ValueError: the input is not (B, 3, H, W) with H and W multiples of 32.
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"Darknet19Encoder expects images (B, 3, H, W), got shape {tuple(images.shape)}")
        h, w = images.shape[-2:]
        if h % self.stride or w % self.stride:
            raise ValueError(
                f"Darknet19Encoder needs H and W to be multiples of {self.stride}, got shape {tuple(images.shape)} "
                f"(resize or pad the images, e.g. to {max(1, round(h / 32)) * 32}x{max(1, round(w / 32)) * 32})"
            )
        fine = self.stride16(images)
        coarse = self.stride32(fine)
        passthrough = darknet_reorg(self.passthrough(fine), 2)
        return self.head(torch.cat([passthrough, coarse], dim=1))


def _layer_arrays(layer: ConvBNLeaky) -> list[torch.Tensor]:
    """The tensors of one conv layer in Darknet's order: beta, gamma, mean, var, weights."""
    bn = layer.bn
    return [bn.bias, bn.weight, bn.running_mean, bn.running_var, layer.conv.weight]


def _layer_size(layer: ConvBNLeaky) -> int:
    return sum(t.numel() for t in _layer_arrays(layer))


def load_darknet_weights(encoder: Darknet19Encoder, path: str | Path) -> int:
    """Load a Darknet binary .weights file into the encoder's conv layers, in file order.

    Layout (pjreddie/darknet src/parser.c, load_weights): int32 major, minor, revision;
    `seen` as int64 if (major * 10 + minor) >= 2 and major < 1000 and minor < 1000, else
    int32; then per conv layer with batch norm, float32 little-endian: bn beta [out],
    bn gamma [out], running_mean [out], running_var [out], conv weights [out * in * k * k].
    As many whole layers load as the file holds (darknet19_448.conv.23: the first 18);
    data after the encoder's last layer (yolov2.weights' detection conv) is ignored.
    Nothing changes unless the whole file checks out.

    Args:
        encoder: the encoder to fill.
        path: the .weights file.

    Returns:
        The number of conv layers loaded (0 to 22).

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is shorter than the header, ends partway through a layer, or
            holds layers of other sizes (written for a different width); the message
            names the file, the layer and the fix.
    """
    path = Path(path)
    with path.open("rb") as f:
        blob = f.read(20)
        if blob[:2] == b"PK":
            raise ValueError(
                f"{path}: this is a zip file (a PyTorch checkpoint?), not a Darknet .weights file; "
                "give it a .pt/.pth name and load it with PPN.load_weights"
            )
        if len(blob) < 12:
            raise ValueError(
                f"{path}: {len(blob)} bytes is shorter than a Darknet .weights header (12 or 20 bytes); "
                "the file is truncated or not a Darknet weights file"
            )
        major, minor, _revision = np.frombuffer(blob[:12], "<i4")
        header = 20 if (major * 10 + minor) >= 2 and major < 1000 and minor < 1000 else 16
        if len(blob) < header:
            raise ValueError(
                f"{path}: {len(blob)} bytes is shorter than its Darknet .weights header ({header} bytes for "
                f"version {major}.{minor}); the file is truncated or not a Darknet weights file"
            )
        layers = encoder.conv_layers()
        sizes = [_layer_size(layer) for layer in layers]
        f.seek(header)
        data = np.fromfile(f, dtype="<f4", count=sum(sizes))

    loaded: list[list[np.ndarray]] = []
    start = 0
    for index, (layer, size) in enumerate(zip(layers, sizes, strict=True), start=1):
        if start == len(data):
            break
        shape = tuple(layer.conv.weight.shape)
        if start + size > len(data):
            raise ValueError(
                f"{path}: the file ends {len(data) - start} floats into conv layer {index} of {len(layers)} "
                f"(weights {shape}, {size} floats with batch norm); the file is truncated or was written for "
                f"another architecture or width (this encoder has width={encoder.width:g}, "
                f"embed_dim={encoder.embed_dim}); re-download/re-export it or pick the matching --config"
            )
        chunk = data[start : start + size]
        out = shape[0]
        arrays = [chunk[i * out : (i + 1) * out] for i in range(4)] + [chunk[4 * out :]]
        if not np.isfinite(chunk).all() or (arrays[3] < 0).any():
            raise ValueError(
                f"{path}: conv layer {index} of {len(layers)} (weights {shape}) does not match the file: "
                "its batch-norm running_var would get negative or non-finite values, so the file's layers have "
                f"other sizes (written for a different width/config; this encoder has width={encoder.width:g}, "
                f"embed_dim={encoder.embed_dim}); use a file made for this architecture, e.g. one written by "
                "save_darknet_weights from the same --config"
            )
        loaded.append(arrays)
        start += size

    with torch.no_grad():
        for layer, arrays in zip(layers, loaded, strict=False):
            for target, values in zip(_layer_arrays(layer), arrays, strict=True):
                target.copy_(torch.from_numpy(values.copy()).view_as(target))
    return len(loaded)


def save_darknet_weights(encoder: Darknet19Encoder, path: str | Path, seen: int = 0) -> None:
    """Write the encoder's conv layers as a Darknet .weights file (the layout load_darknet_weights reads).

    Header: int32 0, 2, 0 and int64 `seen` (images trained on); then each conv layer in
    file order: bn beta, gamma, running_mean, running_var, conv weights, float32 LE.

    Args:
        encoder: the encoder to export.
        path: the file to write (atomically, synthgen.core.files); its parent folder is created.
        seen: the header's image counter.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        f.write(np.array([0, 2, 0], "<i4").tobytes())
        f.write(np.array([seen], "<i8").tobytes())
        for layer in encoder.conv_layers():
            for tensor in _layer_arrays(layer):
                f.write(tensor.detach().cpu().numpy().astype("<f4").tobytes())
