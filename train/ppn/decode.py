"""PPN outputs -> poses per cell (differentiable) and detections (confidence threshold + NMS).

Per cell (g_x, g_y) and class k the network gives a rotation (a quaternion, "quat", or the 6D
representation of Zhou et al. 2019, "rot6d"; train.ppn.network), two centre-offset logits, a depth
value and a confidence logit. They become a pose as in section 3.1:

    c_x = (sigmoid(o_x) + g_x) * cell - 0.5,   c_y likewise         (pixels, pixel-centre convention)
    t_z = depth_ref * exp(d) * f / focal_ref                        (metres; d clamped to +-4)
    t_x = (c_x - p_x) t_z / f_x,  t_y = (c_y - p_y) t_z / f_y       (Eq. 3.1, general K with skew 0)
    R   = R(q / |q|), or Gram-Schmidt of the 6D output (train.geometry.conversions.rotation_6d_to_rotation_matrix)

with f = sqrt(f_x f_y) of the input's K. This is the one place a rotation output becomes a
matrix: every consumer (loss, detections, evaluation, pictures) reads PPNPoses.R.

Two changes to the method's plain t_z regression, both ours:

- The exponential keeps t_z positive and makes the output scale-free around a typical depth of
  the dataset (`depth_ref`, stored with the run).
- The network predicts a *virtual* depth, the depth the object would have under a camera of
  focal length `focal_ref` (also stored with the run): apparent size fixes t_z / f, not t_z. A
  network that never sees K cannot otherwise tell a zoomed image (crop-zoom augmentation, or
  another camera) from a nearer object; with it, the same appearance decodes to the right depth
  under any intrinsics. (A first learning run without it had a median depth error of 33 mm at
  step 1000, the zoom augmentation contradicting the depth targets.)

Inference (`detect`): cells whose class confidence passes a threshold become candidates; per
class, candidates are sorted by confidence and one is removed when the 2D box of its projected
3D bounding box overlaps a kept one with IoU > 0.3 (the method's duplicate removal).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from train.geometry.camera import project
from train.geometry.conversions import quaternion_to_rotation_matrix, rotation_6d_to_rotation_matrix
from train.method import Detection

__all__ = [
    "NMS_IOU",
    "PPNPoses",
    "box_iou",
    "decode_poses",
    "detect",
    "projected_boxes",
    "quaternion_to_rotation_matrix",
]

NMS_IOU = 0.3
DEPTH_LOG_CLAMP = 4.0


@dataclass
class PPNPoses:
    """Every cell's proposal, for B images, C classes, an S x S grid.

    Attributes:
        conf: (B, C, S, S) confidence in [0, 1].
        R: (B, C, S, S, 3, 3). t: (B, C, S, S, 3) metres. centre: (B, C, S, S, 2) pixels (u, v).
        quat: (B, C, S, S, 4) the unit quaternions (w, x, y, z) R was made from, for the
            quaternion loss (train.ppn.losses.rotation_loss); None when the network outputs 6D.
    """

    conf: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    centre: torch.Tensor
    quat: torch.Tensor | None = None


def decode_poses(
    outputs: dict[str, torch.Tensor],
    K: torch.Tensor,
    input_size: int,
    depth_ref: float,
    focal_ref: float | None = None,
) -> PPNPoses:
    """Poses of every cell from raw PPN outputs (module docstring); differentiable.

    Args:
        outputs: "quat" (B, C, 4, S, S) or "rot6d" (B, C, 6, S, S), "offset" (B, C, 2, S, S),
            "depth" (B, C, S, S), "conf" (B, C, S, S).
        K: (B, 3, 3) intrinsics of the network input, pixels.
        input_size: input side in pixels. depth_ref: metres.
        focal_ref: pixels, the focal length the virtual depth refers to; None: the depth output is
            metric (no focal normalisation).
    """
    offset = outputs["offset"]
    B, _, _, S, _ = offset.shape
    cell = input_size / S
    gy, gx = torch.meshgrid(torch.arange(S, device=offset.device), torch.arange(S, device=offset.device), indexing="ij")
    grid = torch.stack([gx, gy], dim=-1).to(offset.dtype)  # (S, S, 2)
    centre = (offset.permute(0, 1, 3, 4, 2).sigmoid() + grid) * cell - 0.5  # (B, C, S, S, 2)
    tz = depth_ref * outputs["depth"].clamp(-DEPTH_LOG_CLAMP, DEPTH_LOG_CLAMP).exp()
    Kb = K.to(offset.dtype).view(B, 1, 1, 1, 3, 3)
    fx, fy, px, py, skew = Kb[..., 0, 0], Kb[..., 1, 1], Kb[..., 0, 2], Kb[..., 1, 2], Kb[..., 0, 1]
    if focal_ref is not None:
        tz = tz * (fx * fy).sqrt() / focal_ref
    ty = (centre[..., 1] - py) * tz / fy
    tx = (centre[..., 0] - px - skew * ty / tz) * tz / fx
    t = torch.stack([tx, ty, tz], dim=-1)
    quat = None
    if "quat" in outputs:
        raw = outputs["quat"].permute(0, 1, 3, 4, 2)
        R = quaternion_to_rotation_matrix(raw)
        quat = raw / raw.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    elif "rot6d" in outputs:
        R = rotation_6d_to_rotation_matrix(outputs["rot6d"].permute(0, 1, 3, 4, 2))
    else:
        raise ValueError(f"PPN outputs hold no rotation ('quat' or 'rot6d'); got keys {sorted(outputs)}")
    return PPNPoses(conf=outputs["conf"].sigmoid(), R=R, t=t, centre=centre, quat=quat)


def projected_boxes(R: torch.Tensor, t: torch.Tensor, corners: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(N, 4) 2D boxes (x0, y0, x1, y1) around the projections of (8, 3) model box corners.

    Args:
        R: (N, 3, 3). t: (N, 3) metres. corners: (8, 3) metres. K: (3, 3).
    """
    cam = corners.unsqueeze(0) @ R.transpose(1, 2) + t.unsqueeze(1)  # (N, 8, 3)
    uv = project(cam, K, min_depth=1e-6)
    return torch.cat([uv.min(dim=1).values, uv.max(dim=1).values], dim=1)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, M) IoU of (N, 4) and (M, 4) boxes (x0, y0, x1, y1)."""
    lo = torch.maximum(a[:, None, :2], b[None, :, :2])
    hi = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (hi - lo).clamp_min(0).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp_min(0).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp_min(0).prod(-1)
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp_min(1e-9)


@torch.no_grad()
def detect(
    poses: PPNPoses,
    K: torch.Tensor,
    box_corners: torch.Tensor,
    conf_threshold: float = 0.1,
    nms_iou: float = NMS_IOU,
    max_detections: int = 50,
) -> list[list[Detection]]:
    """Detections per image: threshold, then per-class NMS on projected 3D boxes.

    Args:
        poses: decode_poses of a batch.
        K: (B, 3, 3) the intrinsics the poses are projected with.
        box_corners: (C, 8, 3) model bounding-box corners per class, metres.
        conf_threshold: minimum confidence of a candidate cell.
        nms_iou: a candidate overlapping a kept one of its class by more than this is removed.
        max_detections: per image, the most confident kept.

    Returns:
        For each image, its detections sorted by decreasing confidence.
    """
    B, C, S, _ = poses.conf.shape
    out: list[list[Detection]] = []
    for b in range(B):
        dets: list[Detection] = []
        for k in range(C):
            conf = poses.conf[b, k].flatten()
            idx = (conf > conf_threshold).nonzero().flatten()
            if len(idx) == 0:
                continue
            idx = idx[conf[idx].argsort(descending=True)]
            R = poses.R[b, k].reshape(-1, 3, 3)[idx]
            t = poses.t[b, k].reshape(-1, 3)[idx]
            boxes = projected_boxes(R, t, box_corners[k].to(R.dtype), K[b].to(R.dtype))
            iou = box_iou(boxes, boxes)
            keep: list[int] = []
            for i in range(len(idx)):
                if all(iou[i, j] <= nms_iou for j in keep):
                    keep.append(i)
            for i in keep:
                cell = int(idx[i])
                dets.append(Detection(k, float(conf[idx[i]]), R[i], t[i], (cell % S, cell // S)))
        dets.sort(key=lambda d: -d.confidence)
        out.append(dets[:max_detections])
    return out
