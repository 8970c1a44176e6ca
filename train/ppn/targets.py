"""PPN training targets: ground-truth instances -> per-cell, per-class grid targets (section 3.1).

For each instance, the object centre c = pi(K, t) (the projection of the model origin, so that
Eq. 3.1 recovers t_x, t_y from c and t_z) falls in grid cell (g_x, g_y) of the S x S grid; the
cell's target is the instance's pose and, in "sigmoid space", its centre offset
c / cell - g in [0, 1) (the PPN predicts sigmoid(x) + g). The confidence target is 1 at that
cell for that class and 0 elsewhere ("presence or absence of that object's centre").

When two instances of one class fall in the same cell, the one nearer the camera (smaller t_z,
the one more likely to be visible) is the cell's target; the other cannot be represented by a
one-proposal-per-cell-and-class network and is counted in ``dropped``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from train.data.batch import Batch
from train.geometry.camera import project

__all__ = ["PPNTargets", "build_ppn_targets", "centre_cells"]


@dataclass
class PPNTargets:
    """Grid targets for a batch (B images, C classes, S x S cells).

    Attributes:
        conf: (B, C, S, S) float32, 1 at an object's centre cell, else 0.
        R: (B, C, S, S, 3, 3) float32 ground-truth rotations at object cells (identity elsewhere).
        t: (B, C, S, S, 3) float32 ground-truth translations, metres (0 elsewhere).
        offset: (B, C, S, S, 2) float32 centre offsets within the cell, in [0, 1).
        dropped: instances that shared a cell with a nearer instance of their class.
    """

    conf: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    offset: torch.Tensor
    dropped: int

    @property
    def object_cells(self) -> torch.Tensor:
        """(B, C, S, S) bool, the cells that carry an object."""
        return self.conf > 0.5


def centre_cells(K: torch.Tensor, t: torch.Tensor, input_size: int, grid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Grid cell and in-cell offset of each object centre.

    Args:
        K: (..., 3, 3) intrinsics of the network input (pixels). t: (..., 3) metres.
        input_size: the input side in pixels; grid: S.

    Returns:
        cell (..., 2) int64 (g_x, g_y) clamped to the grid, offset (..., 2) float in [0, 1).
    """
    uv = project(t, K)
    cell_px = input_size / grid
    pos = (uv + 0.5) / cell_px  # continuous grid coordinates; pixel i spans [i - 0.5, i + 0.5)
    cell = pos.floor().clamp(0, grid - 1)
    offset = (pos - cell).clamp(0.0, 1.0 - 1e-6)
    return cell.long(), offset


def build_ppn_targets(
    batch: Batch, class_table: torch.Tensor, num_classes: int, input_size: int, grid: int
) -> PPNTargets:
    """Targets for a collated batch (image at the network input size, K updated).

    Args:
        batch: its K (B, 3, 3), obj_ids (B, M), R (B, M, 3, 3), t (B, M, 3) and valid (B, M) are read.
        class_table: (max_id + 1,) int64 obj_id -> class index (train.data.objects.ObjectSet.lookup_table).
        num_classes: C. input_size: the input side (px). grid: S.

    Raises:
        ValueError: an instance of an obj_id the run has no class for, naming the id.
    """
    K, obj_ids, R, t, valid = batch.K, batch.obj_ids, batch.R, batch.t, batch.valid
    B, M = obj_ids.shape
    conf = torch.zeros(B, num_classes, grid, grid)
    R_out = torch.eye(3).expand(B, num_classes, grid, grid, 3, 3).clone()
    t_out = torch.zeros(B, num_classes, grid, grid, 3)
    off_out = torch.zeros(B, num_classes, grid, grid, 2)
    depth = torch.full((B, num_classes, grid, grid), float("inf"))
    cell, offset = centre_cells(K.unsqueeze(1).expand(B, M, 3, 3), t, input_size, grid)
    ids = obj_ids.clamp(0, len(class_table) - 1)
    cls = torch.where(obj_ids < len(class_table), class_table[ids], torch.full_like(obj_ids, -1))
    dropped = 0
    for b, m in valid.nonzero().tolist():
        k = int(cls[b, m])
        if k < 0:
            raise ValueError(
                f"sample {b} of the batch has obj_id {int(obj_ids[b, m])}, which is not one of the run's classes"
            )
        gx, gy = int(cell[b, m, 0]), int(cell[b, m, 1])
        z = float(t[b, m, 2])
        if conf[b, k, gy, gx] > 0:
            dropped += 1
            if z >= depth[b, k, gy, gx]:
                continue
        conf[b, k, gy, gx] = 1.0
        depth[b, k, gy, gx] = z
        R_out[b, k, gy, gx] = R[b, m]
        t_out[b, k, gy, gx] = t[b, m]
        off_out[b, k, gy, gx] = offset[b, m]
    return PPNTargets(conf=conf, R=R_out, t=t_out, offset=off_out, dropped=dropped)
