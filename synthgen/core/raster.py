"""A small exact triangle rasteriser in numpy (pixel-centre sampling, no anti-aliasing).

Pixel (u, v) is covered by a triangle when its centre, the integer point (u, v), lies
inside or on the triangle's edges. Every (triangle, pixel) pair inside each triangle's
bounding box is tested with edge functions, fully vectorised, in bounded-size chunks.
Used for silhouettes (coverage only) and for the z-buffered preview sheets.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

__all__ = ["coverage_mask", "covered_pixels", "zbuffer"]

_CHUNK_PAIRS = 2_000_000


def _pixel_boxes(tri_uv: np.ndarray, shape: tuple[int, int]):
    """Signed doubled areas, and the box of pixel centres each triangle may cover, clipped
    to the canvas: (area (m,), lo (m, 2), size (m, 2), keep: indices with a non-empty box
    and a non-degenerate triangle)."""
    h, w = shape
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    lo = np.maximum(np.ceil(tri_uv.min(axis=1)).astype(np.int64), 0)
    hi = np.minimum(np.floor(tri_uv.max(axis=1)).astype(np.int64), [w - 1, h - 1])
    size = hi - lo + 1
    keep = np.flatnonzero((size[:, 0] > 0) & (size[:, 1] > 0) & (np.abs(area) > 1e-12))
    return area, lo, size, keep


def covered_pixels(
    tri_uv: np.ndarray, shape: tuple[int, int]
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield the pixels whose centres lie in each triangle, in chunks.

    Args:
        tri_uv: (m, 3, 2) float64 triangle corners in canvas pixel coordinates (u, v).
        shape: (height, width) of the canvas; pixels outside it are never yielded.

    Yields:
        (face, u, v, bary): (k,) int64 triangle indices, (k,) int64 u and v, and
        (k, 3) float64 barycentric weights of the pixel centre in that triangle.
    """
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]
    area, lo, size, keep = _pixel_boxes(tri_uv, shape)
    if keep.size == 0:
        return
    # Edge function of the edge opposite corner i, as w_i(u, v) = A u + B v + C, scaled by
    # 1 / area so that w_i is the barycentric weight of corner i (inside: all >= 0).
    starts, ends = np.stack([b, c, a], axis=1)[keep], np.stack([c, a, b], axis=1)[keep]
    inv = 1.0 / area[keep, None]
    coef_a = -(ends[..., 1] - starts[..., 1]) * inv
    coef_b = (ends[..., 0] - starts[..., 0]) * inv
    coef_c = -(coef_a * starts[..., 0] + coef_b * starts[..., 1])
    coef = np.concatenate([coef_a, coef_b, coef_c], axis=1)  # (k, 9): A0 A1 A2 B0 B1 B2 C0 C1 C2
    lo, size = lo[keep], size[keep]
    counts = size[:, 0] * size[:, 1]
    bounds = np.searchsorted(np.cumsum(counts), np.arange(_CHUNK_PAIRS, counts.sum(), _CHUNK_PAIRS))
    for part in np.split(np.arange(keep.size), bounds):
        if part.size == 0:
            continue
        n_k = counts[part]
        local = np.repeat(part, n_k)
        offset = np.arange(n_k.sum()) - np.repeat(np.cumsum(n_k) - n_k, n_k)
        bw = size[local, 0]
        u = lo[local, 0] + offset % bw
        v = lo[local, 1] + offset // bw
        e = coef[local]
        bary = e[:, 0:3] * u[:, None] + e[:, 3:6] * v[:, None] + e[:, 6:9]
        inside = (bary >= 0).all(axis=1)
        yield keep[local[inside]], u[inside], v[inside], bary[inside]


def coverage_mask(tri_uv: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(height, width) bool mask of pixels covered by any triangle (see `covered_pixels`).

    Same rule as `covered_pixels`, without barycentrics: each edge function is gathered
    and evaluated as a flat array (about twice as fast; silhouettes are the hot path of
    pose sampling and annotation).
    """
    h, w = shape
    mask = np.zeros(h * w, dtype=bool)
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]
    area, lo, size, keep = _pixel_boxes(tri_uv, shape)
    if keep.size == 0:
        return mask.reshape(h, w)
    sign = np.sign(area[keep])
    edges = []
    for p, q in ((b, c), (c, a), (a, b)):
        p, q = p[keep], q[keep]
        coef_a = -(q[:, 1] - p[:, 1]) * sign
        coef_b = (q[:, 0] - p[:, 0]) * sign
        edges.append((coef_a, coef_b, -(coef_a * p[:, 0] + coef_b * p[:, 1])))
    lo, size = lo[keep], size[keep]
    counts = size[:, 0] * size[:, 1]
    parts = np.array_split(np.arange(keep.size), max(1, int(counts.sum() // _CHUNK_PAIRS) + 1))
    for part in parts:
        n_k = counts[part]
        local = np.repeat(part, n_k)
        offset = np.arange(local.size) - np.repeat(np.cumsum(n_k) - n_k, n_k)
        bw = size[local, 0]
        u = lo[local, 0] + offset % bw
        v = lo[local, 1] + offset // bw
        inside = np.ones(local.size, dtype=bool)
        for coef_a, coef_b, coef_c in edges:
            inside &= coef_a[local] * u + coef_b[local] * v + coef_c[local] >= 0
        mask[v[inside] * w + u[inside]] = True
    return mask.reshape(h, w)


def zbuffer(tri_uv: np.ndarray, tri_depth: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Nearest triangle per pixel.

    Args:
        tri_uv: (m, 3, 2) canvas pixel coordinates of each triangle's corners.
        tri_depth: (m, 3) camera-space depth (z, metres) of each corner.
        shape: (height, width).

    Returns:
        face: (height, width) int64, index of the nearest triangle or -1.
        bary: (height, width, 3) float64 barycentric weights in that triangle.
    """
    h, w = shape
    best = np.full(h * w, np.inf)
    face_map = np.full(h * w, -1, dtype=np.int64)
    bary_map = np.zeros((h * w, 3))
    for face, u, v, bary in covered_pixels(tri_uv, shape):
        # Perspective-correct depth: interpolate 1/z linearly in screen space.
        z = 1.0 / np.einsum("kj,kj->k", bary, 1.0 / tri_depth[face])
        pix = v * w + u
        order = np.lexsort((z, pix))
        pix_s, first = np.unique(pix[order], return_index=True)
        sel = order[first]
        closer = z[sel] < best[pix_s]
        pix_s, sel = pix_s[closer], sel[closer]
        best[pix_s] = z[sel]
        face_map[pix_s] = face[sel]
        bary_map[pix_s] = bary[sel]
    return face_map.reshape(h, w), bary_map.reshape(h, w, 3)
