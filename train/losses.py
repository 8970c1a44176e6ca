"""PPN losses (section 3.3, Eqs. 3.7-3.9): L_PPN = alpha * L_pose + beta * L_conf.

- L_pose: at every cell that carries an object, the mean distance between the model points under
  the ground-truth and the predicted pose (Eq. 3.8, ADD-like); for symmetric classes the
  symmetric variant (Eq. 3.9: for each point under the true pose, the nearest point under the
  predicted pose, as ADD-S / PoseCNN's ShapeMatch loss). Averaged over the batch's object cells.
  Measured in millimetres (BOP units): in metres, L_pose of a 2.5 cm die would be about a
  thousandth of L_conf and the shared encoder would learn from the confidence term alone; the
  method does not state its unit, so this is our choice, made so alpha and beta balance.
- L_conf: squared error between the target and predicted confidence maps, weighted per cell by
  lambda = 5 on object cells and 0.5 on empty cells early in training, and 1 everywhere later
  (section 3.5.3), summed over cells and classes and averaged over images.

alpha, beta = 0.1, 0.05 (section 3.4.3; docs/architecture.md, "Trainer").

`mode="disentangled"` (the default; ours) splits L_pose into a rotation part, the model-point
distance of (R^, t) against (R, t), and a translation part, that of (R, t^), i.e. ||t^ - t||.
At the optimum it is the same loss, but in the coupled Eq. 3.8 a translation error larger than
the object drowns the rotation gradient (all point offsets point along the translation error, and
their rotational parts cancel over the centred model points): a first learning run with it still
had random rotations after 1000 steps. This is the loss disentangling of Simonelli et al.
(MonoDIS, ICCV 2019) applied to the method's ADD-style loss. `mode="coupled"` is Eq. 3.8 as written.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from train.decode import PPNPoses
from train.targets import PPNTargets

__all__ = ["PPNLossWeights", "model_point_distance", "ppn_loss"]

MM_PER_M = 1000.0


@dataclass(frozen=True)
class PPNLossWeights:
    """alpha, beta of Eq. 3.7 and the confidence weights lambda early (object / empty cells) and late."""

    alpha: float = 0.1
    beta: float = 0.05
    lambda_object_early: float = 5.0
    lambda_empty_early: float = 0.5
    lambda_late: float = 1.0


def model_point_distance(
    R_pred: torch.Tensor,
    t_pred: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    symmetric: torch.Tensor,
) -> torch.Tensor:
    """Per-instance mean model-point distance (Eq. 3.8), symmetric variant where flagged (Eq. 3.9).

    Args:
        R_pred, R_gt: (N, 3, 3). t_pred, t_gt: (N, 3) metres.
        points: (N, P, 3) model points of each instance's class, metres.
        symmetric: (N,) bool.

    Returns:
        (N,) distances in metres (differentiable in the prediction).
    """
    gt = points @ R_gt.transpose(1, 2) + t_gt.unsqueeze(1)  # (N, P, 3)
    pred = points @ R_pred.transpose(1, 2) + t_pred.unsqueeze(1)
    dist = (gt - pred).norm(dim=-1).mean(dim=-1)
    if bool(symmetric.any()):
        s = symmetric.nonzero().flatten()
        nearest = torch.cdist(gt[s], pred[s]).min(dim=-1).values.mean(dim=-1)
        dist = dist.index_put((s,), nearest)
    return dist


def ppn_loss(
    poses: PPNPoses,
    targets: PPNTargets,
    class_points: torch.Tensor,
    class_symmetric: torch.Tensor,
    weights: PPNLossWeights = PPNLossWeights(),
    late: bool = False,
    mode: str = "disentangled",
) -> dict[str, torch.Tensor]:
    """The PPN loss of a batch (module docstring).

    Args:
        poses: train.decode.decode_poses of the network outputs.
        targets: train.targets.build_ppn_targets of the batch.
        class_points: (C, P, 3) model points per class, metres (a subset of the M = 10,000 is fine).
        class_symmetric: (C,) bool.
        weights: alpha, beta, lambdas.
        late: use the late confidence weighting (lambda = 1 everywhere).
        mode: "disentangled" or "coupled" (module docstring).

    Returns:
        {"total", "pose" (mm), "conf"} scalar tensors; "pose" is 0 when the batch has no object.
    """
    device = poses.conf.device
    obj = targets.object_cells.to(device)
    b, k, y, x = obj.nonzero(as_tuple=True)
    if mode not in ("disentangled", "coupled"):
        raise ValueError(f"pose loss mode must be 'disentangled' or 'coupled', got {mode!r}")
    if len(b):
        R_pred, t_pred = poses.R[b, k, y, x], poses.t[b, k, y, x]
        R_gt, t_gt = targets.R.to(device)[b, k, y, x], targets.t.to(device)[b, k, y, x]
        pts, sym = class_points[k], class_symmetric[k]
        if mode == "coupled":
            dist = model_point_distance(R_pred, t_pred, R_gt, t_gt, pts, sym)
        else:
            dist = model_point_distance(R_pred, t_gt, R_gt, t_gt, pts, sym) + model_point_distance(
                R_gt, t_pred, R_gt, t_gt, pts, sym
            )
        l_pose = dist.mean() * MM_PER_M
    else:
        l_pose = poses.conf.sum() * 0.0
    conf_gt = targets.conf.to(device)
    if late:
        lam = torch.full_like(conf_gt, weights.lambda_late)
    else:
        lam = torch.where(obj, weights.lambda_object_early, weights.lambda_empty_early)
    l_conf = (lam * (conf_gt - poses.conf) ** 2).sum() / conf_gt.shape[0]
    total = weights.alpha * l_pose + weights.beta * l_conf
    return {"total": total, "pose": l_pose, "conf": l_conf}
