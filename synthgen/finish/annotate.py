"""Per-instance annotations from a render and the posed meshes, with BOP's definitions.

bop_toolkit scripts/calc_gt_info.py defines, per GT instance:
    px_count_all    pixels of the object's full silhouette, rendered alone on a canvas
                    large enough to hold it (BOP renders at 3x the image size)
    px_count_valid  full-silhouette pixels inside the image with a valid depth
    px_count_visib  pixels where the object is visible in the scene
    visib_fract     px_count_visib / px_count_all (occlusion and truncation together)
    bbox_obj        (x, y, w, h) of the full silhouette, not clipped to the image
    bbox_visib      (x, y, w, h) of the visible pixels
                    both [-1, -1, -1, -1] when px_count_visib is 0 (calc_gt_info computes a
                    box only "if px_count_visib > 0"), whatever the silhouette
and masks: mask/ = the full silhouette clipped to the image, mask_visib/ = visible pixels.
Here the full silhouette comes from synthgen.core.silhouette on the silhouette's own
unbounded canvas (nothing is cut off, whatever the size), and visibility comes from the
renderer's exact instance-id map instead of BOP's depth-difference test (our renders
carry ids; real-data BOP has only depth). The visible mask is kept inside the full one,
as BOP's is by construction. in_view_fract (ours) is truncation alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synthgen.core.silhouette import mask_bbox, silhouette

__all__ = ["InstanceAnnotation", "annotate_instances"]

_NO_BOX = (-1, -1, -1, -1)  # BOP's box of an instance with no visible pixel


@dataclass(frozen=True)
class InstanceAnnotation:
    """One instance's gt_info plus its masks. Counts in pixels; boxes (x, y, w, h)."""

    instance_id: int
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float
    in_view_fract: float
    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    mask: np.ndarray
    mask_visib: np.ndarray

    def gt_info(self) -> dict:
        """The BOP scene_gt_info record of this instance."""
        return {
            "bbox_obj": list(self.bbox_obj),
            "bbox_visib": list(self.bbox_visib),
            "px_count_all": self.px_count_all,
            "px_count_valid": self.px_count_valid,
            "px_count_visib": self.px_count_visib,
            "visib_fract": self.visib_fract,
        }


def annotate_instances(
    instance_ids: np.ndarray,
    depth: np.ndarray,
    objects: list[tuple[int, np.ndarray, np.ndarray, bool, np.ndarray, np.ndarray]],
    K: np.ndarray,
) -> list[InstanceAnnotation]:
    """Annotations of every instance of one image.

    Args:
        instance_ids: (H, W) int map, 0 background, k for instance k (exact ids).
        depth: (H, W) float metres, 0 where no object (for px_count_valid).
        objects: (instance_id, vertices, faces, closed, R, t) per instance, in the final
            (post-augmentation) camera; vertices metres, x_cam = R x + t.
        K: (3, 3) final intrinsics.
    """
    height, width = instance_ids.shape
    out = []
    for instance_id, vertices, faces, closed, R, t in objects:
        # Kept: the sampler's final min_in_view check drew the same silhouette (synthgen.scene.sampler).
        sil = silhouette(vertices, faces, R, t, K, (width, height), closed, keep=True)
        mask = sil.image_mask()
        visible = (instance_ids == instance_id) & mask
        px_all = sil.px_count_all
        px_visib = int(visible.sum())
        out.append(
            InstanceAnnotation(
                instance_id=int(instance_id),
                px_count_all=px_all,
                px_count_valid=int((mask & (depth > 0)).sum()),
                px_count_visib=px_visib,
                visib_fract=px_visib / px_all if px_all else 0.0,
                in_view_fract=sil.in_view_fract,
                bbox_obj=mask_bbox(sil.mask, sil.origin) if px_visib else _NO_BOX,
                bbox_visib=mask_bbox(visible),
                mask=mask,
                mask_visib=visible,
            )
        )
    return out
