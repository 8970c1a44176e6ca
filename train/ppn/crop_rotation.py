"""Rotation from an object's own pixels: instance crops, allocentric rotations and a small crop CNN.

The PPN regresses rotation from the stride-32 grid cell that holds an object's centre. A die that
spans 20 px of a 320 px input is less than one cell there, and from scratch on a CPU budget that
cell's features never learned its orientation (BENCHMARKS.md, rotation experiments). This module
lets a network look at the object instead:

- `crop_instances` cuts a square crop around each instance, centred on the projection of its
  translation, of side `CROP_MARGIN` x the projected model diameter, resampled to `size` x `size`
  (bilinear; outside the image is black), optionally jittered in centre and scale.
- A crop fixes the object's rotation relative to the ray through the crop centre (its
  *allocentric* rotation), not relative to the camera axes: the same die seen at the image's edge
  and at its centre looks different under one camera-frame (egocentric) rotation. So the crop
  network predicts R_allo, and `allocentric_to_egocentric` turns it back with the ray rotation
  R_ray (the rotation taking the optical axis +z to the ray): R_ego = R_ray R_allo.
- `CropRotationNet` is a small residual CNN: crop -> a vector (6D rotation, or logits).
- `CropRotationHead` is what PPN's rotation_head "crop" uses: CropRotationNet scoring rotation
  anchors per class (its docstring says why a classification, not a regression).

Pixel convention (docs/architecture.md, "Conventions"): pixel (u, v) integer at pixel centres, so
grid_sample's normalised x (align_corners=False) is (2 u + 1) / W - 1.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from train.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion

__all__ = [
    "CROP_MARGIN",
    "REFINE_DEG",
    "CropRotationHead",
    "CropRotationNet",
    "allocentric_to_egocentric",
    "crop_around",
    "crop_instances",
    "egocentric_to_allocentric",
    "ray_rotation",
    "rolled_allocentric",
    "rotation_anchors",
]

CROP_MARGIN = 1.25  # crop side / projected model diameter
# CropRotationHead.decode: anchors this close to the best one join its weighted mean (a die's modes,
# the rotations that differ by a cube symmetry, are >= 90 degrees apart)
REFINE_DEG = 45.0
_EPS = 1e-9


def ray_rotation(K: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) the rotation about the camera centre taking +z onto the ray through pixel uv (B, 2).

    The smallest such rotation (axis z x d, angle acos d_z); the identity at the principal point.
    """
    ones = torch.ones_like(uv[:, :1])
    d = torch.linalg.solve(K, torch.cat([uv, ones], dim=1).unsqueeze(-1)).squeeze(-1)
    d = d / d.norm(dim=1, keepdim=True)
    z = torch.zeros_like(d)
    z[:, 2] = 1.0
    axis = torch.linalg.cross(z, d, dim=1)
    s = axis.norm(dim=1, keepdim=True)  # sin of the angle
    c = d[:, 2:3]  # cos of the angle
    k = axis / s.clamp_min(_EPS)
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    zero = torch.zeros_like(kx)
    Kx = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], dim=1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=K.dtype, device=K.device).expand_as(Kx)
    return eye + s[:, :, None] * Kx + (1 - c)[:, :, None] * (Kx @ Kx)


def egocentric_to_allocentric(R: torch.Tensor, R_ray: torch.Tensor) -> torch.Tensor:
    """R_allo = R_ray^T R: the rotation as seen along the ray (module docstring)."""
    return R_ray.transpose(-1, -2) @ R


def allocentric_to_egocentric(R_allo: torch.Tensor, R_ray: torch.Tensor) -> torch.Tensor:
    """R_ego = R_ray R_allo, the inverse of `egocentric_to_allocentric`."""
    return R_ray @ R_allo


def rolled_allocentric(R_allo: torch.Tensor, roll: torch.Tensor) -> torch.Tensor:
    """The allocentric rotation a crop turned by `roll` (radians, `crop_around`) shows: Rz(roll)^T R_allo.

    The turned crop is the view of a camera rolled about the ray, whose axes are R_ray Rz(roll).
    """
    c, s = torch.cos(roll), torch.sin(roll)
    zero, one = torch.zeros_like(roll), torch.ones_like(roll)
    Rz = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).view(*roll.shape, 3, 3)
    return Rz.to(R_allo.dtype).transpose(-1, -2) @ R_allo


def crop_instances(
    images: torch.Tensor,
    image_index: torch.Tensor,
    K: torch.Tensor,
    t: torch.Tensor,
    diameter_m: float | torch.Tensor,
    size: int,
    jitter: float = 0.0,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Square crops around instances, and the ray rotation of each crop's centre.

    Args:
        images: (N, 3, H, W) uint8 (0..255) or float (0..1) images.
        image_index: (B,) int64, the image of each instance.
        K: (B, 3, 3) intrinsics of each instance's image (pixels).
        t: (B, 3) translations in metres (the true ones in training, predicted ones at test); z > 0.
        diameter_m: the model diameter in metres, a float or (B,).
        size: the crop side in pixels.
        jitter: in training, the centre moves by up to `jitter` x the side and the side scales by
            up to 1 +- `jitter` (uniform); 0: exact.
        generator: the random source of the jitter.

    Returns:
        crops (B, 3, size, size) float in [0, 1], and R_ray (B, 3, 3) of each crop's (jittered) centre.
    """
    B = len(image_index)
    z = t[:, 2].clamp_min(1e-3)
    uvw = (K @ t.unsqueeze(-1)).squeeze(-1)
    uv = uvw[:, :2] / z[:, None]
    # The side in metres at the object, then in pixels per axis: a resized input (f_x != f_y) still
    # gives an undistorted crop.
    side_m = CROP_MARGIN * torch.as_tensor(diameter_m, dtype=t.dtype, device=t.device).expand(B) / z
    if jitter > 0:
        r = torch.rand(B, 3, generator=generator, dtype=t.dtype, device=t.device) * 2 - 1
        uv = uv + jitter * side_m[:, None] * torch.stack([K[:, 0, 0], K[:, 1, 1]], dim=1) * r[:, :2]
        side_m = side_m * (1 + jitter * r[:, 2])
    return crop_around(images, image_index, K, uv, side_m, size)


def crop_around(
    images: torch.Tensor,
    image_index: torch.Tensor,
    K: torch.Tensor,
    uv: torch.Tensor,
    side: torch.Tensor,
    size: int,
    roll: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Square crops centred on pixels uv, and the ray rotation of each centre.

    Args:
        images: (N, 3, H, W) uint8 (0..255) or float (0..1). image_index: (B,) the image of each crop.
        K: (B, 3, 3) intrinsics. uv: (B, 2) crop centres, pixels.
        side: (B,) the side in normalised camera units (pixels / focal length), so that the crop is
            square in the scene also where f_x != f_y (a resized input).
        size: the crop side in pixels.
        roll: (B,) radians, or None for 0: each crop's axes turned by this angle about its centre
            (the crop's x axis points along (cos, sin) in normalised camera units, y down), the view
            of a camera rolled about the centre's ray (`rolled_allocentric`).

    Returns:
        crops (B, 3, size, size) float in [0, 1] (outside the image: black), R_ray (B, 3, 3).
    """
    B = len(image_index)
    H, W = images.shape[-2:]
    half_x = (side * K[:, 0, 0] / 2).tolist()  # half-widths in pixels
    half_y = (side * K[:, 1, 1] / 2).tolist()
    cos = [1.0] * B if roll is None else torch.cos(roll).tolist()
    sin = [0.0] * B if roll is None else torch.sin(roll).tolist()
    centres = uv.tolist()
    index = image_index.tolist()
    crops = images.new_zeros((B, images.shape[1], size, size), dtype=torch.float32)
    for i in range(B):
        # Only the window the crop samples (its footprint plus the bilinear neighbours) is read and
        # converted to float: gathering whole images per crop cost more than the crop network at 32 px.
        (u, v), hx, hy, c, s = centres[i], half_x[i], half_y[i], cos[i], sin[i]
        ex, ey = hx * (abs(c) + abs(s)), hy * (abs(c) + abs(s))  # the turned square's half extents
        x0, x1 = max(0, math.floor(u - ex) - 1), min(W, math.ceil(u + ex) + 2)
        y0, y1 = max(0, math.floor(v - ey) - 1), min(H, math.ceil(v + ey) + 2)
        if x1 <= x0 or y1 <= y0:
            continue  # wholly outside the image: black
        window = images[index[i], :, y0:y1, x0:x1]
        window = window.float() / 255.0 if window.dtype == torch.uint8 else window.float()
        w, h = x1 - x0, y1 - y0
        # affine grid: output (-1..1) -> the window's normalised coordinates around uv, the output's
        # (a, b) at the pixel offset (hx (c a - s b), hy (s a + c b))
        theta = torch.tensor(
            [
                [2 * hx * c / w, -2 * hx * s / w, (2 * (u - x0) + 1) / w - 1],
                [2 * hy * s / h, 2 * hy * c / h, (2 * (v - y0) + 1) / h - 1],
            ],
            device=window.device,
        )
        grid = F.affine_grid(theta[None], [1, window.shape[0], size, size], align_corners=False)
        crops[i] = F.grid_sample(window[None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]
    return crops, ray_rotation(K.to(uv.dtype), uv)


class _Block(nn.Module):
    """Two 3x3 conv-BN-ReLU with a residual (1x1 strided projection when the shape changes)."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.skip = (
            nn.Identity()
            if stride == 1 and cin == cout
            else nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + self.skip(x))


class CropRotationNet(nn.Module):
    """(B, 3, S, S) crops in [0, 1] -> (B, outputs): a 6D rotation (its bias at the identity) or logits.

    A stem and four residual stages (stride 2 each, `width` x (2, 4, 8, 16) channels), global
    average pooling and two linear layers.
    """

    def __init__(self, width: int = 16, outputs: int = 6):
        super().__init__()
        w = width
        self.stem = nn.Sequential(nn.Conv2d(3, w, 3, 1, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True))
        self.stages = nn.Sequential(
            _Block(w, 2 * w, 2), _Block(2 * w, 4 * w, 2), _Block(4 * w, 8 * w, 2), _Block(8 * w, 16 * w, 2)
        )
        self.head = nn.Sequential(nn.Linear(16 * w, 16 * w), nn.ReLU(inplace=True), nn.Linear(16 * w, outputs))
        nn.init.normal_(self.head[-1].weight, std=1e-3)
        with torch.no_grad():
            self.head[-1].bias.zero_()
            if outputs >= 6:  # a 6D rotation output starts at the identity
                self.head[-1].bias[:6] = torch.tensor([1.0, 0, 0, 0, 1.0, 0])

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(crops))

    def features(self, crops: torch.Tensor) -> torch.Tensor:
        """(B, 16 * width) the pooled features the head reads."""
        x = (crops - 0.45) / 0.25
        return self.stages(self.stem(x)).mean(dim=(-1, -2))


class CropRotationHead(nn.Module):
    """Per-class rotation from instance crops, as a classification over rotation anchors.

    A die is a cube: its 24 rotations give one silhouette, only the pips tell them apart. A
    regression of such a rotation (6D, L2) is pulled toward the mean of the equivalent-looking
    candidates, which is no rotation at all, and learned nothing on our budget (BENCHMARKS.md, crop
    probe); regressing modulo the cube's symmetries plus classifying which one learned little more.
    A classification represents the ambiguity instead of averaging it: the head scores `anchors`
    rotations spread over SO(3) (`rotation_anchors`), trained with cross-entropy toward a soft
    target, a Gaussian of width `sigma_deg` in geodesic distance around the true allocentric
    rotation (and around each of its listed-symmetry equivalents R S, for a class whose models_info
    lists symmetries). Until it reads the pips, the network's best answer is the 24 equivalent
    anchors at once, which is the shape learned; the pips then pick one.

    The rotation is the best anchor, refined by the probability-weighted mean of the anchors
    within `REFINE_DEG` of it (quaternion mean): anchors are ~8 degrees from a rotation (median), the
    mean of a soft target decodes within 2 degrees (tested).

    Args:
        symmetries: per class (index k), its (S_k, 3, 3) model-frame symmetry rotations, identity
            first ((1, 3, 3) identity for an asymmetric class).
        size: crop side in pixels. width: CropRotationNet's channel width.
        anchors: the number of rotation anchors. sigma_deg: the soft target's width.
        shared: one set of anchor logits for every class instead of one per class. It suits
            classes whose model frames agree (the animal toys: +z up, facing +x), so that each
            logit learns from every crop and not from a C-th of them; the targets still use each
            class's own symmetries.
    """

    def __init__(
        self,
        symmetries: list,
        size: int = 64,
        width: int = 16,
        anchors: int = 4096,
        sigma_deg: float = 15.0,
        shared: bool = False,
    ):
        super().__init__()
        self.size = int(size)
        self.num_classes = len(symmetries)
        self.shared = bool(shared)
        self.sigma = float(np.radians(sigma_deg))
        count = max(len(g) for g in symmetries)
        padded = np.tile(np.eye(3), (self.num_classes, count, 1, 1))
        valid = np.zeros((self.num_classes, count), bool)
        for k, g in enumerate(symmetries):
            padded[k, : len(g)] = np.asarray(g, np.float64).reshape(-1, 3, 3)
            valid[k, : len(g)] = True
        self.register_buffer("symmetries", torch.from_numpy(padded).float())
        self.register_buffer("symmetries_valid", torch.from_numpy(valid))
        self.register_buffer("anchors", rotation_anchors(anchors))
        self.register_buffer("anchor_quats", _anchor_quaternions(anchors))
        self.net = CropRotationNet(width, outputs=(1 if self.shared else self.num_classes) * anchors)
        with torch.no_grad():
            self.net.head[-1].bias.zero_()

    def forward(self, crops: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) crops of instances of (B,) classes -> (B, anchors) logits of their allocentric rotation."""
        out = self.per_class_logits(self.net(crops))
        return out[torch.arange(len(crops), device=crops.device), classes]

    def per_class_logits(self, head_out: torch.Tensor) -> torch.Tensor:
        """The network head's (B, outputs) -> (B, C, anchors) logits, each class's set (one set shared:
        a view of it for every class)."""
        if self.shared:
            return head_out.view(len(head_out), 1, -1).expand(-1, self.num_classes, -1)
        return head_out.view(len(head_out), self.num_classes, -1)

    def targets(self, R_allo: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        """(B, anchors) soft targets (rows sum to 1) for true allocentric rotations R_allo (B, 3, 3)."""
        equivalent = R_allo[:, None] @ self.symmetries[classes]  # (B, S, 3, 3)
        cos = ((torch.einsum("bsij,nij->bsn", equivalent, self.anchors) - 1) / 2).clamp(-1, 1)
        w = torch.exp(-(torch.acos(cos) ** 2) / (2 * self.sigma**2))
        w = (w * self.symmetries_valid[classes][:, :, None]).sum(dim=1)
        return w / w.sum(dim=1, keepdim=True).clamp_min(1e-12)

    def loss(self, crops: torch.Tensor, classes: torch.Tensor, R_allo: torch.Tensor) -> torch.Tensor:
        """The cross-entropy of the crops' logits against `targets`, a mean over the crops."""
        return self.loss_from_logits(self(crops, classes), classes, R_allo)

    def loss_from_logits(self, logits: torch.Tensor, classes: torch.Tensor, R_allo: torch.Tensor) -> torch.Tensor:
        """`loss` for logits already computed (`forward`), e.g. inside the PPN's forward pass."""
        return -(self.targets(R_allo, classes) * F.log_softmax(logits, dim=1)).sum(dim=1).mean()

    def rotation(self, crops: torch.Tensor, classes: torch.Tensor, R_ray: torch.Tensor) -> torch.Tensor:
        """(B, 3, 3) egocentric rotations (model -> camera) of the crops' instances (class docstring)."""
        return allocentric_to_egocentric(self.decode(self(crops, classes)), R_ray)

    def decode(self, logits: torch.Tensor) -> torch.Tensor:
        """(B, anchors) logits -> (B, 3, 3) allocentric rotations: the best anchor, refined locally."""
        p = logits.softmax(dim=1)
        best = self.anchor_quats[p.argmax(dim=1)]  # (B, 4)
        dots = best @ self.anchor_quats.T  # (B, anchors): |q_best . q_a| = cos(angle / 2)
        near = dots.abs() >= float(np.cos(np.radians(REFINE_DEG) / 2))
        signed = self.anchor_quats[None] * dots.sign()[..., None]  # each anchor on best's hemisphere
        q = ((p * near)[..., None] * signed).sum(dim=1)
        return quaternion_to_rotation_matrix(q / q.norm(dim=1, keepdim=True).clamp_min(1e-12))


def _anchor_quaternions(n: int) -> torch.Tensor:
    return rotation_matrix_to_quaternion(rotation_anchors(n).double()).float()


def rotation_anchors(n: int) -> torch.Tensor:
    """(n, 3, 3) rotations spread evenly over SO(3): the Super-Fibonacci spiral (Alexa, CVPR 2022).

    Quaternion i of n: s = i + 1/2, r = sqrt(s / n), R = sqrt(1 - s / n), alpha = 2 pi s / phi,
    beta = 2 pi s / psi with phi = sqrt(2) and psi the real root of psi^4 = psi + 4; q = (r sin alpha,
    r cos alpha, R sin beta, R cos beta). Deterministic, so a checkpoint's logits keep their meaning.
    """
    phi, psi = 2.0**0.5, 1.533751168755204288118041
    s = torch.arange(n, dtype=torch.float64) + 0.5
    r, R = (s / n).sqrt(), (1 - s / n).sqrt()
    alpha, beta = 2 * torch.pi * s / phi, 2 * torch.pi * s / psi
    q = torch.stack([r * alpha.sin(), r * alpha.cos(), R * beta.sin(), R * beta.cos()], dim=1)
    return quaternion_to_rotation_matrix(q).float()
