"""An object's silhouette under a pose, on a canvas as large as the silhouette itself.

BOP's px_count_all counts the object's full silhouette, including the part that falls
outside the image (bop_toolkit calc_gt_info renders on an enlarged canvas). Here the
canvas is the silhouette's own pixel bounding box on the unbounded image plane, so
nothing is cut off, and in_view_fract = pixels inside the image / all pixels.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from synthgen.core.geometry import project_points, transform_points
from synthgen.core.raster import coverage_mask

__all__ = ["MAX_CANVAS_PIXELS", "NEAR_PLANE", "Silhouette", "mask_bbox", "silhouette"]

NEAR_PLANE = 1e-3  # metres; a vertex closer than this to the camera plane has no projection
MAX_CANVAS_PIXELS = 50_000_000


@dataclass(frozen=True)
class Silhouette:
    """Full silhouette of one object.

    Attributes:
        mask: (h, w) bool, the silhouette on its own canvas.
        origin: (u0, v0), image-plane pixel coordinate of mask[0, 0].
        image_size: (width, height) of the camera image.
    """

    mask: np.ndarray
    origin: tuple[int, int]
    image_size: tuple[int, int]

    @cached_property
    def px_count_all(self) -> int:
        """Pixels of the whole silhouette on the unbounded image plane."""
        return int(self.mask.sum())

    def image_mask(self) -> np.ndarray:
        """(height, width) bool: the silhouette clipped to the image (a new array each call)."""
        return self._image_mask.copy()

    @cached_property
    def _image_mask(self) -> np.ndarray:
        width, height = self.image_size
        out = np.zeros((height, width), dtype=bool)
        u0, v0 = self.origin
        h, w = self.mask.shape
        iu0, iv0 = max(u0, 0), max(v0, 0)
        iu1, iv1 = min(u0 + w, width), min(v0 + h, height)
        if iu1 > iu0 and iv1 > iv0:
            out[iv0:iv1, iu0:iu1] = self.mask[iv0 - v0 : iv1 - v0, iu0 - u0 : iu1 - u0]
        return out

    @cached_property
    def px_count_in_image(self) -> int:
        """Silhouette pixels inside the image."""
        return int(self._image_mask.sum())

    @property
    def in_view_fract(self) -> float:
        """Truncation alone: px_count_in_image / px_count_all (0 for an empty silhouette)."""
        total = self.px_count_all
        return self.px_count_in_image / total if total else 0.0

    def bbox(self) -> tuple[int, int, int, int]:
        """BOP bbox_obj (x, y, w, h) of the full silhouette, not clipped; (-1,)*4 if empty."""
        return mask_bbox(self.mask, self.origin)


def mask_bbox(mask: np.ndarray, origin: tuple[int, int] = (0, 0)) -> tuple[int, int, int, int]:
    """BOP (x, y, w, h) of a boolean mask's True pixels, offset by origin; (-1,)*4 if empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return (-1, -1, -1, -1)
    cols = np.flatnonzero(mask.any(axis=0))
    x, y = int(cols[0]) + origin[0], int(rows[0]) + origin[1]
    return (x, y, int(cols[-1] - cols[0]) + 1, int(rows[-1] - rows[0]) + 1)


_RECENT: OrderedDict[bytes, Silhouette] = OrderedDict()  # the last few silhouettes, by content
_RECENT_SIZE = 16
_RECENT_LOCK = threading.Lock()


def _key(vertices, faces, R, t, K, image_size, closed) -> bytes:
    h = hashlib.blake2b(digest_size=20)
    for a in (vertices, faces, R, t, K):
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    h.update(repr((tuple(image_size), bool(closed))).encode())
    return h.digest()


def silhouette(
    vertices: np.ndarray,
    faces: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    closed: bool = False,
    keep: bool = False,
) -> Silhouette:
    """Rasterise the posed mesh on its own unbounded canvas.

    Args:
        vertices: (n, 3) model points, metres. faces: (m, 3) int.
        R, t: pose, x_cam = R x + t (metres). K: (3, 3) intrinsics.
        image_size: (width, height) of the image, for the clipped counts.
        closed: the mesh is watertight with outward normals; then only camera-facing
            triangles are drawn (every covered ray enters through one), about half the work.
        keep: look the silhouette up among the last few kept ones, by the content of the
            arguments (mesh, pose, K, size), and keep it there with a read-only mask. The
            sampler's final min_in_view check and the annotation of the same image ask for
            the same silhouette, bit for bit, so the second costs a hash. Off by default:
            the hash costs about a quarter of a rasterisation, wasted on a silhouette no
            one asks for again (the sampler's pose attempts).

    Raises:
        ValueError: when a vertex lies behind the near plane (z < NEAR_PLANE), or the
            silhouette's canvas would exceed MAX_CANVAS_PIXELS (object at the lens).
    """
    if not keep:
        return _silhouette(vertices, faces, R, t, K, image_size, closed)
    key = _key(vertices, faces, R, t, K, image_size, closed)
    with _RECENT_LOCK:
        if (known := _RECENT.get(key)) is not None:
            _RECENT.move_to_end(key)
            return known
    sil = _silhouette(vertices, faces, R, t, K, image_size, closed)
    sil.mask.flags.writeable = False
    with _RECENT_LOCK:
        _RECENT[key] = sil
        while len(_RECENT) > _RECENT_SIZE:
            _RECENT.popitem(last=False)
    return sil


def _silhouette(vertices, faces, R, t, K, image_size, closed) -> Silhouette:
    cam = transform_points(vertices, R, t)
    if cam[:, 2].min() < NEAR_PLANE:
        raise ValueError(f"object crosses the camera plane (min z {cam[:, 2].min():.4f} m < {NEAR_PLANE} m)")
    uv = project_points(cam, K)
    # Per column: numpy's reduction over axis 0 of an (n, 2) array runs 2 elements at a time.
    u0, v0 = (int(np.floor(uv[:, c].min())) for c in (0, 1))
    u1, v1 = (int(np.ceil(uv[:, c].max())) for c in (0, 1))
    w, h = int(u1 - u0 + 1), int(v1 - v0 + 1)
    if w * h > MAX_CANVAS_PIXELS:
        raise ValueError(f"silhouette canvas {w}x{h} px exceeds {MAX_CANVAS_PIXELS} px (object too close)")
    # A closed mesh is drawn by its camera-facing triangles only: those whose projection
    # has a negative signed area with v down (for z > 0 the sign of the projected area is
    # the sign of n . a, the 3D facing test), or a positive one under a reflection.
    facing = (-1 if np.linalg.det(R) > 0 else 1) if closed else 0
    tri = np.take(uv - [u0, v0], faces, axis=0)  # (m, 3, 2): numpy's uv[faces] is 9x slower
    return Silhouette(coverage_mask(tri, (h, w), facing), (int(u0), int(v0)), tuple(image_size))
