"""MARN's refinement step around a pose estimate: crops, the render, the update, and the loss L_ref.

One refinement iteration for B object estimates (method 3.2, Fig. 3.3):

1. the crop window of each estimate (train.marn.crop_window: "zoom", the default, or the method's
   "fixed" 256 px window), centred on the projection of its translation;
2. the image crop I_im cut from that window, pixels outside the projected box padded by
   epsilon = 10 px masked (train.marn.crop_window.mask_crops), and the render I_r of the object alone
   at the estimate through the crop's intrinsics (train.marn.crop_render);
3. MARN on the two crops gives the residual; train.marn.pose_update applies it (R_new = dR R, and the
   translation update of the mode, "deepim" by default).

`refine` repeats this K times, each iteration starting from the previous one's pose, detached (no
gradient flows between iterations, as in DeepIM), and returns every iteration's pose, so an
evaluation scores iteration 0 (the input) to K. L_ref is PPN's point-matching term applied to the refined
pose ("the same loss term used in PPN", method 3.3): train.ppn.losses.model_point_distance.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from train.marn.crop_render import CropRender, CropRequest
from train.marn.crop_window import CropWindows, crop_windows, cut_crops, mask_crops
from train.marn.pose_update import apply_pose_delta

__all__ = ["RefineCrops", "refine", "refinement_crops", "render_crops"]

RenderMany = Callable[[Sequence[CropRequest]], list[CropRender]]


@dataclass(frozen=True)
class RefineCrops:
    """The two crops MARN compares for B estimates, and where they came from.

    Attributes:
        image: (B, 3, S, S) the image crops, masked outside the padded projected box.
        render: (B, 3, S, S) the renders of the objects alone at the estimates (black elsewhere).
        side: (B,) the crop windows' sides, image pixels (what the "deepim" update scales by).
    """

    image: torch.Tensor
    render: torch.Tensor
    side: torch.Tensor


def render_crops(
    render_many: RenderMany,
    models_dir: str,
    obj_ids: Sequence[int],
    R: torch.Tensor,
    t: torch.Tensor,
    windows: CropWindows,
    seed: int = 0,
) -> torch.Tensor:
    """(B, 3, S, S) float32 renders of each object at (R, t) through its window's K_crop.

    Args:
        render_many: train.marn.crop_render.CropRenderer.render_many or CropRenderPool.render_many.
        models_dir: the BOP models folder. obj_ids: (B) BOP ids. R, t: (B, 3, 3), (B, 3) metres.
        windows: B windows (their K_crop and size). seed: the sampler seed of the first crop.
    """
    R_np, t_np, K_np = (x.detach().double().cpu().numpy() for x in (R, t, windows.K_crop))
    requests = [
        CropRequest(models_dir, int(obj_ids[i]), R_np[i], t_np[i], K_np[i], windows.size, seed + i)
        for i in range(len(obj_ids))
    ]
    renders = render_many(requests)
    if not renders:
        return torch.zeros(0, 3, windows.size, windows.size)
    return torch.from_numpy(np.stack([r.rgb for r in renders])).permute(0, 3, 1, 2).contiguous()


def refinement_crops(
    images: torch.Tensor,
    image_index: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    box_corners: torch.Tensor,
    size: int,
    window: str,
    render: Callable[[CropWindows], torch.Tensor],
) -> RefineCrops:
    """The image and render crops of B estimates (module docstring, steps 1-2).

    Args:
        images: (N, 3, H, W) float images in [0, 1]. image_index: (B,) the image of each estimate.
        K: (B, 3, 3) each estimate's image intrinsics, pixels.
        R, t: (B, 3, 3), (B, 3) the estimates, metres.
        box_corners: (B, 8, 3) each estimate's model box, metres.
        size: S, the crop side. window: "zoom" or "fixed".
        render: windows -> (B, 3, S, S) renders at (R, t) (e.g. `render_crops` with the ids bound).
    """
    windows = crop_windows(R.detach().double(), t.detach().double(), K.double(), box_corners.double(), size, window)
    windows = CropWindows(*(x.float() for x in (windows.centre, windows.side, windows.box, windows.K_crop)), size)
    image = mask_crops(cut_crops(images, windows, image_index), windows)
    return RefineCrops(image, render(windows).to(image.device, image.dtype), windows.side)


def refine(
    marn: torch.nn.Module,
    crops_at: Callable[[torch.Tensor, torch.Tensor], RefineCrops],
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    iterations: int,
    mode: str = "deepim",
    first: RefineCrops | None = None,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Poses after each of `iterations` refinement steps, the input first: [(R_0, t_0), ..., (R_K, t_K)].

    Args:
        marn: train.marn.network.MARN (its mode: call eval() for inference).
        crops_at: (R, t) -> RefineCrops at those estimates (`refinement_crops` with the images bound).
        K: (B, 3, 3) image intrinsics. R, t: (B, 3, 3), (B, 3) the initial estimates, metres.
        iterations: K >= 0. mode: the pose update ("deepim" or "plain", train.marn.pose_update).
        first: the crops at the initial estimates when already made (e.g. rendered by a DataLoader worker).

    Each step starts from the previous pose detached; the returned poses of steps >= 1 carry the
    gradient of their own step only.
    """
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    poses = [(R, t)]
    for k in range(iterations):
        R_k, t_k = (x.detach() for x in poses[-1])
        crops = first if (k == 0 and first is not None) else crops_at(R_k, t_k)
        out = marn(crops.image, crops.render)
        poses.append(apply_pose_delta(R_k, t_k, out["delta_quat"], out["delta_t"], K, mode, crop_side=crops.side))
    return poses
