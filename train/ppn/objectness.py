"""Stage 1 of the two-stage PPN (train.ppn.two_stage_network): class-agnostic grid targets, losses and proposals.

Targets (`objectness_targets`), for an S x S grid over the N x N input (cell = N / S pixels):

- An instance's centre c = pi(K, t) and apparent size s = f d / t_z (f = sqrt(f_x f_y) of the
  input, d the class's model diameter; the projected diameter, pixels). Every cell whose centre
  lies within s / 2 of c, and the cell holding c, is a *positive* of that instance. A cell two
  instances claim belongs to the nearer one (smaller t_z), as the method's one proposal per cell.
- A positive's targets: objectness 1, the offset of c from the cell's centre in cells
  ((c + 0.5) / cell - (g + 0.5), any sign, up to about s / 2 cell), log(s / SIZE_REF_PX).
- An instance less than `IGNORE_BELOW_VISIB` visible makes its cells *ignored* (no objectness loss)
  unless a more visible one claims them: being hidden, it is neither to be found nor to be denied.

Losses (`objectness_losses`), each of order 1 from the first step:

- objectness: the focal loss (Lin et al. 2017, alpha 0.25, gamma 2) summed over every
  non-ignored cell and divided by the number of positives. No late switch of weights.
- offset: L1 in cells, the mean over positives.
- size: L1 of the log size, the mean over positives.

Proposals (`proposals`): cells above a threshold, most confident first; one is dropped when its
centre is within `NMS_FRACTION` of the larger apparent size of a kept one (every covered cell of an
object predicts the same centre).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from train.geometry.camera import project
from train.ppn.two_stage_network import SIZE_REF_PX

__all__ = [
    "FOCAL_ALPHA",
    "FOCAL_GAMMA",
    "IGNORE_BELOW_VISIB",
    "NMS_FRACTION",
    "GridTargets",
    "Proposals",
    "apparent_size",
    "decode_grid",
    "focal_loss",
    "objectness_losses",
    "objectness_targets",
    "proposals",
]

FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0
IGNORE_BELOW_VISIB = 0.1
NMS_FRACTION = 0.3


@dataclass
class GridTargets:
    """Stage 1's targets for B images on an S x S grid.

    Attributes:
        objectness: (B, S, S) float32, 1 at positive cells, else 0.
        weight: (B, S, S) float32, 0 at ignored cells, else 1.
        offset: (B, S, S, 2) float32, cells (x, y) from the cell centre to the owner's centre.
        log_size: (B, S, S) float32, log(s / SIZE_REF_PX) of the owner.
        owner: (B, S, S) int64, the instance slot (index into the batch's M) owning the cell, -1 if none.
        centre_cell: (B, M) int64, the flat cell index (g_y S + g_x) holding each instance's centre,
            -1 for an instance that is not a target (invalid, behind the camera, centre outside).
        uv: (B, M, 2) float32 centres, pixels. size: (B, M) float32 apparent sizes, pixels.
    """

    objectness: torch.Tensor
    weight: torch.Tensor
    offset: torch.Tensor
    log_size: torch.Tensor
    owner: torch.Tensor
    centre_cell: torch.Tensor
    uv: torch.Tensor
    size: torch.Tensor

    @property
    def positives(self) -> torch.Tensor:
        """(B, S, S) bool."""
        return self.objectness > 0.5


def apparent_size(K: torch.Tensor, t: torch.Tensor, diameter: torch.Tensor) -> torch.Tensor:
    """s = sqrt(f_x f_y) d / t_z, pixels: the projected model diameter. K (..., 3, 3), t (..., 3), d (...)."""
    f = (K[..., 0, 0] * K[..., 1, 1]).sqrt()
    return f * diameter / t[..., 2].clamp_min(1e-6)


def objectness_targets(
    K: torch.Tensor,
    t: torch.Tensor,
    diameter: torch.Tensor,
    valid: torch.Tensor,
    visib_fract: torch.Tensor,
    input_size: int,
    grid: int,
) -> GridTargets:
    """Targets for a batch (module docstring).

    Args:
        K: (B, 3, 3) of the network input. t: (B, M, 3) metres. diameter: (B, M) metres of each
            instance's class. valid: (B, M) bool. visib_fract: (B, M), NaN when unknown (counts as visible).
        input_size: N, pixels. grid: S.
    """
    B, M = valid.shape
    cell = input_size / grid
    K = K.float()
    t = t.float()
    uv = project(t, K[:, None]).float()  # (B, M, 2)
    size = apparent_size(K[:, None], t, diameter.float())
    inside = (uv[..., 0] >= -0.5) & (uv[..., 0] < input_size - 0.5) & (uv[..., 1] >= -0.5)
    inside &= uv[..., 1] < input_size - 0.5
    usable = valid & (t[..., 2] > 0) & inside
    pos = (uv + 0.5) / cell  # grid coordinates
    g = torch.arange(grid, dtype=torch.float32, device=t.device) + 0.5
    cy, cx = torch.meshgrid(g, g, indexing="ij")  # cell centres in grid coordinates
    dx = pos[..., 0, None, None] - cx  # (B, M, S, S)
    dy = pos[..., 1, None, None] - cy
    radius = (size / 2 / cell)[..., None, None]
    centre_cell = pos.floor().clamp(0, grid - 1).long()
    flat = centre_cell[..., 1] * grid + centre_cell[..., 0]
    own_cell = F.one_hot(flat, grid * grid).view(B, M, grid, grid).bool()
    covers = ((dx**2 + dy**2) <= radius**2) | own_cell
    covers &= usable[..., None, None]
    hidden = visib_fract < IGNORE_BELOW_VISIB  # NaN compares False: visible
    depth = torch.where(hidden, t[..., 2] + 1e6, t[..., 2])  # a visible claimant wins over a hidden one
    depth = torch.where(covers, depth[..., None, None], torch.full_like(dx, math.inf))
    nearest = depth.argmin(dim=1)  # (B, S, S)
    claimed = covers.any(dim=1)
    owner = torch.where(claimed, nearest, torch.full_like(nearest, -1))
    idx = nearest[:, None]  # (B, 1, S, S)
    owner_hidden = hidden.gather(1, nearest.view(B, -1)).view(B, grid, grid)
    objectness = (claimed & ~owner_hidden).float()
    weight = 1.0 - (claimed & owner_hidden).float()
    offset = torch.stack([dx.gather(1, idx)[:, 0], dy.gather(1, idx)[:, 0]], dim=-1)
    offset = offset * objectness[..., None]
    log_size = (size / SIZE_REF_PX).clamp_min(1e-6).log().gather(1, nearest.view(B, -1)).view(B, grid, grid)
    log_size = log_size * objectness
    return GridTargets(
        objectness=objectness,
        weight=weight,
        offset=offset,
        log_size=log_size,
        owner=owner,
        centre_cell=torch.where(usable, flat, torch.full_like(flat, -1)),
        uv=uv,
        size=size,
    )


def focal_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The weighted focal loss summed over cells, divided by max(1, number of positives)."""
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p = logits.sigmoid()
    p_t = p * target + (1 - p) * (1 - target)
    alpha = FOCAL_ALPHA * target + (1 - FOCAL_ALPHA) * (1 - target)
    loss = alpha * (1 - p_t) ** FOCAL_GAMMA * ce * weight
    return loss.sum() / target.sum().clamp_min(1.0)


def objectness_losses(grid_out: torch.Tensor, targets: GridTargets) -> dict[str, torch.Tensor]:
    """{"objectness", "offset", "size"} of stage 1's (B, 4, S, S) output (module docstring)."""
    positives = targets.positives
    logits = grid_out[:, 0]
    out = {"objectness": focal_loss(logits, targets.objectness, targets.weight)}
    n = positives.sum().clamp_min(1)
    offset = grid_out[:, 1:3].permute(0, 2, 3, 1)
    out["offset"] = ((offset - targets.offset).abs().sum(-1) * positives).sum() / n
    out["size"] = ((grid_out[:, 3] - targets.log_size).abs() * positives).sum() / n
    return out


@dataclass
class GridPoses:
    """Every cell's decoded proposal: score (B, S, S) in [0, 1], centre (B, S, S, 2) pixels, size (B, S, S) pixels."""

    score: torch.Tensor
    centre: torch.Tensor
    size: torch.Tensor


def decode_grid(grid_out: torch.Tensor, input_size: int) -> GridPoses:
    """Stage 1's raw output -> each cell's objectness, centre (pixels) and apparent size (pixels)."""
    S = grid_out.shape[-1]
    cell = input_size / S
    g = torch.arange(S, dtype=grid_out.dtype, device=grid_out.device) + 0.5
    gy, gx = torch.meshgrid(g, g, indexing="ij")
    centre = torch.stack([gx + grid_out[:, 1], gy + grid_out[:, 2]], dim=-1) * cell - 0.5
    size = SIZE_REF_PX * grid_out[:, 3].clamp(-6, 6).exp()
    return GridPoses(score=grid_out[:, 0].sigmoid(), centre=centre, size=size)


@dataclass
class Proposals:
    """One image's proposals, most confident first.

    score (P,); centre (P, 2) and size (P,) in pixels; cell (P,) the flat cell index (g_y S + g_x).
    """

    score: torch.Tensor
    centre: torch.Tensor
    size: torch.Tensor
    cell: torch.Tensor


def suppress(score: torch.Tensor, centre: torch.Tensor, size: torch.Tensor) -> list[int]:
    """Indices kept by the centre-distance NMS (module docstring), in decreasing score."""
    order = score.argsort(descending=True).tolist()
    keep: list[int] = []
    for i in order:
        if all(
            float((centre[i] - centre[j]).norm()) >= NMS_FRACTION * float(torch.maximum(size[i], size[j])) for j in keep
        ):
            keep.append(i)
    return keep


def proposals(poses: GridPoses, threshold: float, max_proposals: int = 50) -> list[Proposals]:
    """Per image, the cells above `threshold` after the centre-distance NMS (module docstring)."""
    out = []
    for b in range(poses.score.shape[0]):
        score = poses.score[b].flatten()
        idx = (score > threshold).nonzero().flatten()
        centre = poses.centre[b].reshape(-1, 2)[idx]
        size = poses.size[b].flatten()[idx]
        keep = torch.tensor(suppress(score[idx], centre, size), dtype=torch.long)[:max_proposals]
        if len(keep) == 0:
            keep = torch.zeros(0, dtype=torch.long)
        out.append(Proposals(score[idx][keep], centre[keep], size[keep], idx[keep]))
    return out
