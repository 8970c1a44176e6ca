"""Hand-made batches for tests: a train.data.batch.Batch of given instances, the rest filled in."""

from __future__ import annotations

import torch

from train.data.batch import Batch


def instance_batch(
    K: torch.Tensor,
    obj_ids: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    valid: torch.Tensor,
    image: torch.Tensor | None = None,
    visib_fract: torch.Tensor | None = None,
    key: list[str] | None = None,
    K_source: torch.Tensor | None = None,
) -> Batch:
    """A Batch of B images with M instance slots: K (B, 3, 3), obj_ids (B, M), R (B, M, 3, 3), t (B, M, 3),
    valid (B, M). Without an image, (B, 3, 1, 1) zeros; without visib_fract, unknown (NaN, as for a
    sample without gt_info); bbox_visib unknown; keys "0", "1", ..."""
    B, M = obj_ids.shape
    return Batch(
        image=torch.zeros(B, 3, 1, 1) if image is None else image,
        K=K,
        obj_ids=obj_ids,
        R=R,
        t=t,
        visib_fract=torch.full((B, M), float("nan")) if visib_fract is None else visib_fract,
        bbox_visib=torch.full((B, M, 4), float("nan")),
        valid=valid,
        key=[str(b) for b in range(B)] if key is None else key,
        K_source=K_source,
    )
