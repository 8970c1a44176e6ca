"""One decoded sample in NumPy, as the trainer reads it: `ArraySample`, and the one place that reads
`synthgen.dataset.shards.decode_sample`'s result (`array_sample`).

Every per-sample step of the trainer after decoding (the transforms of train.data.transforms, the
tensors of train.data.batch.sample_to_tensors, the prediction sheet of train.run.visualize) reads an
ArraySample's attributes, never decode_sample's DecodedSample, so a change of what decode_sample
returns changes `array_sample` alone.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from synthgen.dataset.shards import DecodedSample

__all__ = ["ArraySample", "array_sample"]


@dataclass(frozen=True)
class ArraySample:
    """A sample as decoded (docs/architecture.md, "Dataset on disk"; metres, camera frame), or resized.

    Attributes:
        key: the sample key.
        image: (H, W, 3) uint8 sRGB.
        K: (3, 3) float64 pixels, the intrinsics of `image`.
        obj_ids: the instances' BOP object ids (N).
        poses: per instance (R (3, 3) model -> camera, t (3,) metres).
        gt_info: per instance its BOP gt_info.json record (visib_fract, bbox_visib, ...), or None
            when the sample has none (e.g. an imported BOP split).
        masks: (N, H, W) bool full silhouettes, or None (not decoded, or not stored).
        masks_visib: (N, H, W) bool visible pixels, or None.
        K_source: (3, 3) float64, only after a train.data.transforms resize: K of the image as stored.
    """

    key: str
    image: np.ndarray
    K: np.ndarray
    obj_ids: Sequence[int] = ()
    poses: Sequence[tuple[np.ndarray, np.ndarray]] = ()
    gt_info: Sequence[Mapping[str, Any]] | None = None
    masks: np.ndarray | None = None
    masks_visib: np.ndarray | None = None
    K_source: np.ndarray | None = None


def array_sample(decoded: DecodedSample) -> ArraySample:
    """An ArraySample of a `synthgen.dataset.shards.decode_sample` result (its key, image, K, obj_ids,
    poses, gt_info, masks and masks_visib; depth and the synthgen record are not read)."""
    return ArraySample(
        key=str(decoded.key),
        image=decoded.image,
        K=decoded.K,
        obj_ids=decoded.obj_ids,
        poses=decoded.poses,
        gt_info=decoded.gt_info,
        masks=decoded.masks,
        masks_visib=decoded.masks_visib,
    )
