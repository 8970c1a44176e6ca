"""The Multi-Attentional Refinement Network (method chapter 3, section 3.2, 3.3 and 3.4.3 "MARN").

MARN takes two crops of the same size around an object, the observed image crop I_im and a
render I_r of the object at the current pose estimate, and regresses the pose residual that
moves the render onto the image. Its three blocks (Fig. 3.3):

1. Feature extraction (3.2.2). A visual embedding network (ResNet-18 encoder, 4 up-sampling
   layers as decoder), the same weights for both crops, gives F_im and F_r, d_em = 32 channels
   at crop resolution. FlowNetS on the stacked crops gives the flow (2 channels, crop pixels);
   F_r warped by it (bilinear, Eq. 3.2-3.3) is F_w, and F_im+ = [F_im, flow] (d_em + 2).
2. Spatial multi-attention (3.2.3). Two 1x1 convs on F_w give N maps s_i, each softmaxed over
   its H x W pixels (Eq. 3.4) into a_i; the features are a_i * F_im+ for each i, concatenated
   ((d_em + 2) N channels, Eq. 3.5). `orthogonality_loss` is Eq. 3.6 / 3.11.
3. Residual pose estimation (3.2.4). Three 3x3 convs down to 8 channels, one fully connected
   layer, then two fully connected output layers: the delta quaternion (4) and the delta
   translation (delta c_x, delta c_y, delta t_z). train.marn.pose_update applies them to a pose.

The ablation variants of Tables 3.3 and 3.6 (`MARNConfig.variant`):

    variant  head input                                  flow  attention
    v1       [F_im, F_r]                2 d_em           no    no
    v2       [F_im+, F_w]               2 d_em + 2       yes   no
    v3       a_1 * F_im+                d_em + 2         yes   1 map
    v4       [a_i * F_im+]_i            (d_em + 2) N     yes   N maps  (the method's MARN)

Choices the method leaves open, ours: the decoder's up-sampling layers are 4x4/2 transposed
convs (stride 32 -> 2) followed by a bilinear resize to the crop (the same as FlowNetS's output);
no skip connections (the method names none). The attention's first 1x1 conv keeps d_em
channels. The head's three convs have stride 2 and 64, 32, 8 channels: with stride 1 the fully
connected layer would see 8 H W inputs (524,288 at 256 x 256). The hidden fully connected layer
has `fc_dim` outputs.

Pretrained weights (3.4.3: ImageNet ResNet-18, FlowNetS) load with
train.backbones.resnet.load_resnet18_weights(model.embedding.encoder, path) and
train.backbones.flownet.load_flownets_weights(model.flownet, path); nothing is downloaded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from train.backbones.darknet import scale_channels
from train.backbones.flownet import FLOWNET_MEAN, FlowNetS
from train.backbones.resnet import IMAGENET_MEAN, IMAGENET_STD, ResNet18

__all__ = [
    "MARN",
    "MARN_CONFIGS",
    "VARIANTS",
    "MARNConfig",
    "VisualEmbedding",
    "marn_config",
    "orthogonality_loss",
    "warp_by_flow",
]

VARIANTS = ("v1", "v2", "v3", "v4")
IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)  # (w, x, y, z)
FINAL_INIT_STD = 1e-3  # the output layers start near zero: a fresh MARN predicts (almost) no change
HEAD_CHANNELS = (64, 32, 8)  # the residual block's three 3x3 convs, ending at the method's 8
HEAD_STRIDE = 2
DECODER_CHANNELS = (256, 128, 64)  # the first three up-sampling layers at width 1; the fourth gives d_em
CROP_MULTIPLE = 64  # FlowNetS's conv6 stride (ResNet's 32 divides it)


@dataclass(frozen=True)
class MARNConfig:
    """The MARN architecture.

    Attributes:
        name: a label ("full", "tiny", ...) used in messages.
        crop_size: the side of both square input crops in pixels, a multiple of 64 (256 in the method).
        resnet_width: the embedding encoder's channel multiplier (1.0 = ResNet-18); it scales the
            decoder's channels too.
        flownet_width: FlowNetS's channel multiplier (1.0 = FlowNetS).
        d_em: the channels of the visual embedding F_im, F_r (32 in the method).
        num_attention: N, the number of attention maps (variant v4; v3 has exactly 1).
        variant: "v1" .. "v4", the method's ablations (module docstring); "v4" is MARN.
        fc_dim: the outputs of the head's hidden fully connected layer.
    """

    name: str
    crop_size: int
    resnet_width: float
    flownet_width: float
    d_em: int = 32
    # The method does not give N. 8 maps can cover the 8 corners of a box-like object (a die's
    # corners, each seen from at most 3 faces), and keep the head's input at 34 x 8 = 272 channels.
    num_attention: int = 8
    variant: str = "v4"
    fc_dim: int = 256

    def __post_init__(self) -> None:
        where = f"MARNConfig {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"MARNConfig: name must be a non-empty string, got {self.name!r}")
        if not _is_int(self.crop_size) or self.crop_size < CROP_MULTIPLE or self.crop_size % CROP_MULTIPLE:
            raise ValueError(
                f"{where}: crop_size must be a positive multiple of {CROP_MULTIPLE} (FlowNetS's stride; the "
                f"method's is 256), got {self.crop_size!r}"
            )
        for field in ("resnet_width", "flownet_width"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{where}: {field} must be a positive number (1.0 = full width), got {value!r}")
        for field in ("d_em", "num_attention", "fc_dim"):
            value = getattr(self, field)
            if not _is_int(value) or value < 1:
                raise ValueError(f"{where}: {field} must be a positive int, got {value!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"{where}: variant must be one of {list(VARIANTS)}, got {self.variant!r}")
        if self.variant == "v3" and self.num_attention != 1:
            raise ValueError(
                f"{where}: variant 'v3' has a single attention map, got num_attention={self.num_attention}; "
                "set num_attention=1 (marn_config does) or use variant 'v4'"
            )

    @property
    def uses_flow(self) -> bool:
        """Whether the variant has FlowNetS (all but v1)."""
        return self.variant != "v1"

    @property
    def attention_maps(self) -> int:
        """The number of attention maps the variant computes: 0 (v1, v2), 1 (v3) or N (v4)."""
        return self.num_attention if self.variant in ("v3", "v4") else 0

    @property
    def head_channels(self) -> int:
        """The channels of the features the residual block reads (module docstring's table)."""
        plus = self.d_em + 2
        return {"v1": 2 * self.d_em, "v2": plus + self.d_em}.get(self.variant, plus * self.attention_maps)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


MARN_CONFIGS: dict[str, MARNConfig] = {
    # The method's network (3.4.3): 256 x 256 crops, ResNet-18, FlowNetS, d_em = 32.
    "full": MARNConfig("full", 256, 1.0, 1.0),
    # A narrow one for CPU runs and tests: 64 x 64 crops, quarter-width ResNet, eighth-width FlowNetS.
    "tiny": MARNConfig("tiny", 64, 0.25, 0.125, fc_dim=64),
}


def marn_config(name: str, variant: str = "v4") -> MARNConfig:
    """The named architecture from MARN_CONFIGS as ablation `variant` (v3 gets num_attention=1).

    Raises:
        ValueError: unknown name or variant (the message lists the known ones).
    """
    if name not in MARN_CONFIGS:
        raise ValueError(f"unknown MARN config {name!r}; expected one of {sorted(MARN_CONFIGS)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown MARN variant {variant!r}; expected one of {list(VARIANTS)}")
    base = MARN_CONFIGS[name]
    return replace(base, variant=variant, num_attention=1 if variant == "v3" else base.num_attention)


def _conv_bn_relu(in_ch: int, out_ch: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True)
    )


def _up(in_ch: int, out_ch: int, bias: bool = False) -> nn.ConvTranspose2d:
    return nn.ConvTranspose2d(in_ch, out_ch, 4, stride=2, padding=1, bias=bias)


class VisualEmbedding(nn.Module):
    """MARN's visual feature embedding network: ResNet-18 encoder + 4 up-sampling layers.

    Layer4's stride-32 features go through three up-sampling layers (4x4/2 transposed conv, BN,
    ReLU) and a fourth (4x4/2 transposed conv with bias, no activation: the embedding is signed)
    to d_em channels at stride 2, then a bilinear resize to the input size.

    Args:
        width: the ResNet's channel multiplier (it scales the decoder's channels too).
        d_em: the embedding's channels.

    Input: (B, 3, H, W) normalised with IMAGENET_MEAN / IMAGENET_STD, H and W multiples of 32.
    Output: (B, d_em, H, W).
    """

    def __init__(self, width: float, d_em: int) -> None:
        super().__init__()
        self.encoder = ResNet18(width, num_classes=None)
        in_ch = self.encoder.channels[-1]
        layers: list[nn.Module] = []
        for channels in DECODER_CHANNELS:
            out = scale_channels(channels, width)
            layers += [_up(in_ch, out), nn.BatchNorm2d(out), nn.ReLU(inplace=True)]
            in_ch = out
        layers.append(_up(in_ch, d_em, bias=True))
        self.decoder = nn.Sequential(*layers)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, d_em, H, W)."""
        features = self.decoder(self.encoder.features(images))
        return F.interpolate(features, size=images.shape[-2:], mode="bilinear", align_corners=False)


def warp_by_flow(features: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward-warp features by a flow (Eq. 3.2-3.3): out(x) = bilinear sample of features at x + flow(x).

    Pixel (u, v) is the pixel centre (docs/architecture.md, "Conventions"), so grid_sample's
    normalised coordinate (align_corners=False) is (2 u + 1) / W - 1. Samples outside the map
    read 0. Differentiable in both inputs (the gradients of [88]).

    Args:
        features: (B, C, H, W).
        flow: (B, 2, H, W) displacement (dx, dy) in pixels of the feature map.

    Returns:
        (B, C, H, W) the warped features.
    """
    h, w = features.shape[-2:]
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=flow.dtype, device=flow.device),
        torch.arange(w, dtype=flow.dtype, device=flow.device),
        indexing="ij",
    )
    u = xs + flow[:, 0]
    v = ys + flow[:, 1]
    grid = torch.stack([(2 * u + 1) / w - 1, (2 * v + 1) / h - 1], dim=-1)
    return F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def orthogonality_loss(attention: torch.Tensor) -> torch.Tensor:
    """L_orth = || A~^T A~ - I ||_F (Eq. 3.6 / 3.11), the mean over the batch.

    A~ = [a~_1 .. a~_N] (HW x N) holds each map flattened as a column, so A~^T A~ is the N x N
    Gram matrix of the maps. The norm is the Frobenius norm (not squared) of each sample's
    N x N difference; the reduction is the mean over the batch. For softmax maps (each sums to 1)
    the loss is 0 exactly when the maps are one-hot on distinct pixels, and it grows as maps
    overlap (off-diagonal terms) or spread out (the diagonal |a_i|^2 falls below 1).

    Args:
        attention: (B, N, H, W) attention maps.

    Returns:
        () the loss, in attention's dtype.

    Raises:
        ValueError: attention is not 4-dimensional.
    """
    if attention.ndim != 4:
        raise ValueError(f"orthogonality_loss expects attention maps (B, N, H, W), got shape {tuple(attention.shape)}")
    maps = attention.flatten(2)  # (B, N, HW) = A~^T
    gram = maps @ maps.transpose(1, 2)
    eye = torch.eye(maps.shape[1], dtype=maps.dtype, device=maps.device)
    return torch.linalg.matrix_norm(gram - eye, ord="fro").mean()


class MARN(nn.Module):
    """Multi-Attentional Refinement Network (module docstring: blocks, variants, our choices).

    Args:
        config: the architecture (MARN_CONFIGS or marn_config).

    Attributes:
        embedding: the shared VisualEmbedding for both crops.
        flownet: FlowNetS (None for variant v1).
        attention: the two 1x1 convs F_w -> N summarised maps s_i (None for v1, v2).
        head: the three 3x3 convs to 8 channels and the hidden fully connected layer.
        rotation, translation: the output layers (fc_dim -> 4, fc_dim -> 3).
    """

    def __init__(self, config: MARNConfig) -> None:
        super().__init__()
        self.config = config
        d_em = config.d_em
        self.embedding = VisualEmbedding(config.resnet_width, d_em)
        self.flownet = FlowNetS(config.flownet_width) if config.uses_flow else None
        self.attention: nn.Sequential | None = None
        if config.attention_maps:
            self.attention = nn.Sequential(
                nn.Conv2d(d_em, d_em, 1), nn.ReLU(inplace=True), nn.Conv2d(d_em, config.attention_maps, 1)
            )
        convs: list[nn.Module] = []
        in_ch = config.head_channels
        for channels in HEAD_CHANNELS:
            convs.append(_conv_bn_relu(in_ch, channels, HEAD_STRIDE))
            in_ch = channels
        side = config.crop_size // HEAD_STRIDE ** len(HEAD_CHANNELS)
        self.head = nn.Sequential(
            *convs, nn.Flatten(), nn.Linear(in_ch * side * side, config.fc_dim), nn.ReLU(inplace=True)
        )
        self.rotation = nn.Linear(config.fc_dim, 4)
        self.translation = nn.Linear(config.fc_dim, 3)
        for layer, bias in ((self.rotation, IDENTITY_QUAT), (self.translation, (0.0, 0.0, 0.0))):
            nn.init.normal_(layer.weight, std=FINAL_INIT_STD)
            with torch.no_grad():
                layer.bias.copy_(torch.tensor(bias))
        self.register_buffer("imagenet_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("imagenet_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("flownet_mean", torch.tensor(FLOWNET_MEAN).view(1, 3, 1, 1), persistent=False)

    def set_flow_trainable(self, flag: bool) -> None:
        """Freeze (False) or unfreeze (True) FlowNetS's parameters (3.4.3: frozen for the first two epochs).

        A frozen FlowNetS still runs and passes gradients to its inputs; its parameters get
        requires_grad=False, so they get no gradient (and an optimiser skips them). Nothing to do
        for variant v1, which has no FlowNetS.
        """
        if self.flownet is not None:
            self.flownet.requires_grad_(bool(flag))

    def forward(self, image_crop: torch.Tensor, render_crop: torch.Tensor) -> dict[str, torch.Tensor | None]:
        """The pose residual that moves the render onto the image.

        Args:
            image_crop: (B, 3, S, S) I_im, float RGB in [0, 1], S = config.crop_size.
            render_crop: (B, 3, S, S) I_r, the render at the current pose, cropped the same way.

        Returns:
            A dict:
                "delta_quat": (B, 4) the relative rotation's quaternion (w, x, y, z), not normalised
                    (train.marn.pose_update normalises it); (1, 0, 0, 0) is no rotation.
                "delta_t": (B, 3) (delta c_x, delta c_y, delta t_z), in the units of the pose
                    update mode it is trained for (train.marn.pose_update).
                "flow": (B, 2, S, S) FlowNetS's flow in crop pixels, image -> render (flow(x) is
                    where pixel x of the image crop lies in the render crop), or None (v1).
                "attention": (B, N, S, S) the attention maps a_i, each summing to 1, or None (v1, v2).

        Raises:
            ValueError: the crops are not both (B, 3, S, S).
        """
        s = self.config.crop_size
        for name, crop in (("image_crop", image_crop), ("render_crop", render_crop)):
            if crop.ndim != 4 or crop.shape[1] != 3 or crop.shape[2] != s or crop.shape[3] != s:
                raise ValueError(
                    f"MARN config {self.config.name!r} expects {name} (B, 3, {s}, {s}), got shape "
                    f"{tuple(crop.shape)}; crop to {s}x{s} or pick the config made for this size"
                )
        if image_crop.shape[0] != render_crop.shape[0]:
            raise ValueError(
                f"MARN: image_crop and render_crop must have the same batch size, got {image_crop.shape[0]} "
                f"and {render_crop.shape[0]}"
            )
        b = image_crop.shape[0]
        # One pass through the shared embedding for both crops.
        both = torch.cat([image_crop, render_crop], dim=0)
        f_im, f_r = self.embedding((both - self.imagenet_mean) / self.imagenet_std).split(b, dim=0)
        flow = attention = None
        if self.flownet is None:
            features = torch.cat([f_im, f_r], dim=1)
        else:
            flow = self.flownet(torch.cat([image_crop - self.flownet_mean, render_crop - self.flownet_mean], dim=1))
            f_w = warp_by_flow(f_r, flow)
            f_im_plus = torch.cat([f_im, flow], dim=1)
            if self.attention is None:
                features = torch.cat([f_im_plus, f_w], dim=1)
            else:
                logits = self.attention(f_w)
                attention = logits.flatten(2).softmax(dim=-1).view_as(logits)
                # (B, N, 1, S, S) * (B, 1, d_em + 2, S, S) -> (B, N (d_em + 2), S, S), map-major.
                features = (attention.unsqueeze(2) * f_im_plus.unsqueeze(1)).flatten(1, 2)
        hidden = self.head(features)
        return {
            "delta_quat": self.rotation(hidden),
            "delta_t": self.translation(hidden),
            "flow": flow,
            "attention": attention,
        }
