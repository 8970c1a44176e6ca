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

Options (PPNLossOptions; ours, all off by default, which is the loss above exactly):

- `pose_weights` (w_R, w_T): L_pose = w_R * rotation part + w_T * translation part (disentangled
  mode only; coupled has no parts).
- `rot_loss_weight` W: adds W * L_rot to the total, L_rot = the mean over the object cells of a
  direct rotation error in [0, 1] (`rotation_loss`): 1 - |<q^, q>| for a quaternion output (q^
  normalised; q and -q are one rotation), ||R^ - R||_F^2 / 8 = (1 - cos angle) / 2 for a 6D
  output. For a symmetric class the minimum over R S, S its model-frame symmetry rotations
  (identity included; continuous ones discretised as train.data.objects does). Unitless, while
  alpha * L_pose is in 0.1 mm: W = 1 weighs a 180 degree error like 10 mm of L_pose.
- `sym_early` F: ppn_loss's `all_symmetric` (set by the method for steps < F * planned steps)
  makes the rotation part of L_pose (the whole L_pose when coupled) use the symmetric Eq. 3.9
  for every class, so a die first learns the cube's orientation up to its 24 rotations, then
  the pips. The translation part and L_rot keep the classes' own symmetry flags.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from train.data.objects import ObjectSet
from train.geometry.conversions import rotation_matrix_to_quaternion
from train.ppn.decode import PPNPoses
from train.ppn.targets import PPNTargets

__all__ = [
    "PPNLossOptions",
    "PPNLossWeights",
    "class_loss_points",
    "model_point_distance",
    "ppn_loss",
    "rotation_loss",
]

MM_PER_M = 1000.0


@dataclass(frozen=True)
class PPNLossWeights:
    """alpha, beta of Eq. 3.7 and the confidence weights lambda early (object / empty cells) and late."""

    alpha: float = 0.1
    beta: float = 0.05
    lambda_object_early: float = 5.0
    lambda_empty_early: float = 0.5
    lambda_late: float = 1.0


@dataclass(frozen=True)
class PPNLossOptions:
    """Our options on top of Eq. 3.7 (module docstring); the defaults leave the loss unchanged.

    Attributes:
        pose_weights: (w_R, w_T), the weights of L_pose's rotation and translation parts.
        rot_loss_weight: W of the direct rotation term (0: off).
        sym_early: the fraction of the planned steps during which every class's rotation part
            is symmetric (0: off; the method turns it into ppn_loss's `all_symmetric`).

    Raises:
        ValueError: a weight that is negative or not finite, a fraction outside [0, 1].
    """

    pose_weights: tuple[float, float] = (1.0, 1.0)
    rot_loss_weight: float = 0.0
    sym_early: float = 0.0

    def __post_init__(self) -> None:
        weights = self.pose_weights
        if not isinstance(weights, Sequence) or len(weights) != 2 or not all(_is_number(w) and w >= 0 for w in weights):
            raise ValueError(f"pose_weights must be two finite numbers >= 0 (rotation, translation), got {weights!r}")
        object.__setattr__(self, "pose_weights", (float(weights[0]), float(weights[1])))
        if not _is_number(self.rot_loss_weight) or self.rot_loss_weight < 0:
            raise ValueError(f"rot_loss_weight must be a finite number >= 0, got {self.rot_loss_weight!r}")
        if not _is_number(self.sym_early) or not 0.0 <= self.sym_early <= 1.0:
            raise ValueError(f"sym_early must be a fraction of the planned steps in [0, 1], got {self.sym_early!r}")


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def rotation_loss(
    R_pred: torch.Tensor, R_gt: torch.Tensor, symmetries: torch.Tensor, quat_pred: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-instance direct rotation error in [0, 1], the minimum over each instance's symmetries.

    With `quat_pred`: 1 - |<q^, q_s>|, q_s the quaternion of R_gt S (sign-invariant: q^ and -q^
    score alike); without: ||R_pred - R_gt S||_F^2 / 8 = (1 - cos angle) / 2 (the 6D output).

    Args:
        R_pred, R_gt: (N, 3, 3). symmetries: (N, S, 3, 3) model-frame symmetry rotations of each
            instance's class, the identity among them. quat_pred: (N, 4) unit quaternions (w, x, y, z)
            R_pred was made from, or None.

    Returns:
        (N,) errors, differentiable in the prediction; 0 at the ground truth.
    """
    R_sym = R_gt.unsqueeze(1) @ symmetries  # (N, S, 3, 3): every equivalent ground truth
    if quat_pred is not None:
        q_sym = rotation_matrix_to_quaternion(R_sym.detach())
        err = 1.0 - (quat_pred.unsqueeze(1) * q_sym).sum(dim=-1).abs()
    else:
        err = ((R_pred.unsqueeze(1) - R_sym) ** 2).sum(dim=(-1, -2)) / 8.0
    return err.min(dim=1).values


def class_loss_points(
    objects: ObjectSet, n: int, seed: int, device: torch.device | str
) -> tuple[torch.Tensor, torch.Tensor]:
    """(C, n, 3) model points (a seeded random subset per class, metres) and (C,) symmetric flags.

    What `model_point_distance` reads for PPN's L_pose and MARN's L_ref (settings.loss_points per class).
    """
    rng = np.random.default_rng(seed)
    pts = []
    for c in objects.classes:
        idx = rng.choice(len(c.points), size=min(n, len(c.points)), replace=False)
        pts.append(torch.from_numpy(c.points[idx]))
    return torch.stack(pts).to(device), torch.tensor([c.symmetric for c in objects.classes], device=device)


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
    options: PPNLossOptions = PPNLossOptions(),
    all_symmetric: bool = False,
    class_symmetries: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The PPN loss of a batch (module docstring).

    Args:
        poses: train.ppn.decode.decode_poses of the network outputs.
        targets: train.ppn.targets.build_ppn_targets of the batch.
        class_points: (C, P, 3) model points per class, metres (a subset of the M = 10,000 is fine).
        class_symmetric: (C,) bool.
        weights: alpha, beta, lambdas.
        late: use the late confidence weighting (lambda = 1 everywhere).
        mode: "disentangled" or "coupled" (module docstring).
        options: pose weights and the direct rotation term (PPNLossOptions; its sym_early is the
            caller's, who passes `all_symmetric`).
        all_symmetric: the symmetric Eq. 3.9 for every class in L_pose's rotation part.
        class_symmetries: (C, S, 3, 3) symmetry rotations per class, identity included (padded
            with identities), for the direct rotation term; None: the identity alone.

    Returns:
        {"total", "pose" (mm), "conf"} scalar tensors, and "rot" (L_rot) when
        options.rot_loss_weight > 0; "pose" and "rot" are 0 when the batch has no object.

    Raises:
        ValueError: an unknown mode, or pose weights other than (1, 1) with mode "coupled".
    """
    device = poses.conf.device
    obj = targets.object_cells.to(device)
    b, k, y, x = obj.nonzero(as_tuple=True)
    if mode not in ("disentangled", "coupled"):
        raise ValueError(f"pose loss mode must be 'disentangled' or 'coupled', got {mode!r}")
    if mode == "coupled" and options.pose_weights != (1.0, 1.0):
        raise ValueError(
            f"pose_weights {options.pose_weights} need the disentangled L_pose (the coupled Eq. 3.8 has no "
            "rotation and translation parts); drop --pose-weights or use --pose-loss disentangled"
        )
    l_rot = None
    if len(b):
        R_pred, t_pred = poses.R[b, k, y, x], poses.t[b, k, y, x]
        R_gt, t_gt = targets.R.to(device)[b, k, y, x], targets.t.to(device)[b, k, y, x]
        pts, sym = class_points[k], class_symmetric[k]
        sym_rot = torch.ones_like(sym) if all_symmetric else sym
        if mode == "coupled":
            dist = model_point_distance(R_pred, t_pred, R_gt, t_gt, pts, sym_rot)
        else:
            w_rot, w_trans = options.pose_weights
            dist = w_rot * model_point_distance(R_pred, t_gt, R_gt, t_gt, pts, sym_rot) + w_trans * (
                model_point_distance(R_gt, t_pred, R_gt, t_gt, pts, sym)
            )
        l_pose = dist.mean() * MM_PER_M
        if options.rot_loss_weight > 0:
            if class_symmetries is None:
                syms = torch.eye(3, dtype=R_gt.dtype, device=device).expand(len(b), 1, 3, 3)
            else:
                syms = class_symmetries.to(device=device, dtype=R_gt.dtype)[k]
            quat = None if poses.quat is None else poses.quat[b, k, y, x]
            l_rot = rotation_loss(R_pred, R_gt, syms, quat).mean()
    else:
        l_pose = poses.conf.sum() * 0.0
    if options.rot_loss_weight > 0 and l_rot is None:
        l_rot = poses.conf.sum() * 0.0
    conf_gt = targets.conf.to(device)
    if late:
        lam = torch.full_like(conf_gt, weights.lambda_late)
    else:
        lam = torch.where(obj, weights.lambda_object_early, weights.lambda_empty_early)
    l_conf = (lam * (conf_gt - poses.conf) ** 2).sum() / conf_gt.shape[0]
    total = weights.alpha * l_pose + weights.beta * l_conf
    if l_rot is None:
        return {"total": total, "pose": l_pose, "conf": l_conf}
    return {"total": total + options.rot_loss_weight * l_rot, "pose": l_pose, "conf": l_conf, "rot": l_rot}
