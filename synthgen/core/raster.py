"""A small exact triangle rasteriser in numpy (pixel-centre sampling, no anti-aliasing).

Pixel (u, v) is covered by a triangle when its centre, the integer point (u, v), lies
inside or on the triangle's edges: every edge function A u + B v + C, oriented to be
positive inside, is >= 0 there. The rasteriser works on spans: for every (triangle, row)
pair of a triangle's bounding box it solves the three edge inequalities for the first
and last covered u, then corrects each end by one pixel where the float division
rounded across the edge, by evaluating the edge function itself at the candidate. So
the pixels are exactly those at which the edge functions, evaluated in float64 as
A * u + B * v + C, are all >= 0 (the test of a brute-force per-pixel rasteriser), and
the work grows with the triangles' rows and covered pixels, not with their boxes.
Used for silhouettes (coverage only), for the pose-exact warp of ids and depth, and for
the z-buffered preview sheets.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

__all__ = ["coverage_mask", "covered_pixels", "nearest_depth", "signed_areas", "zbuffer"]

_CHUNK_PIXELS = 2_000_000  # covered pixels yielded per chunk by covered_pixels


def _doubled_areas(u: list[np.ndarray], v: list[np.ndarray]) -> np.ndarray:
    """(b - a) x (c - a) of triangles given as corner coordinates u[j], v[j], j = a, b, c."""
    (au, bu, cu), (av, bv, cv) = u, v
    return (bu - au) * (cv - av) - (bv - av) * (cu - au)


def signed_areas(tri_uv: np.ndarray) -> np.ndarray:
    """(m,) twice the signed area (b - a) x (c - a) of each (3, 2) triangle in (u, v).

    With v pointing down, a camera-facing triangle of a mesh with outward normals has a
    negative area (a positive one seen in a mirror): the facing test of `coverage_mask`.
    """
    tri_uv = np.asarray(tri_uv, dtype=np.float64)
    return _doubled_areas([tri_uv[:, j, 0] for j in range(3)], [tri_uv[:, j, 1] for j in range(3)])


class _Triangles:
    """Triangles as contiguous 1-D corner coordinates (u[j], v[j] for corner j), with the
    signed doubled area and the box of pixel centres each may cover, clipped to the canvas.

    1-D arrays throughout: in numpy, strided (m, 3, 2) slices, (n, 3) broadcasting,
    np.where and reductions over a length-3 axis each cost several times more.
    """

    def __init__(self, tri_uv: np.ndarray, shape: tuple[int, int], facing: int = 0):
        tri_uv = np.asarray(tri_uv, dtype=np.float64)
        h, w = shape
        self.u = [np.ascontiguousarray(tri_uv[:, j, 0]) for j in range(3)]
        self.v = [np.ascontiguousarray(tri_uv[:, j, 1]) for j in range(3)]
        (au, bu, cu), (av, bv, cv) = self.u, self.v
        self.area = _doubled_areas(self.u, self.v)
        self.lo_u = np.maximum(np.ceil(np.minimum(np.minimum(au, bu), cu)), 0.0)
        self.lo_v = np.maximum(np.ceil(np.minimum(np.minimum(av, bv), cv)), 0.0)
        hi_u = np.minimum(np.floor(np.maximum(np.maximum(au, bu), cu)), w - 1.0)
        hi_v = np.minimum(np.floor(np.maximum(np.maximum(av, bv), cv)), h - 1.0)
        solid = (hi_u >= self.lo_u) & (hi_v >= self.lo_v) & (np.abs(self.area) > 1e-12)
        if facing:  # keep only the triangles whose area has this sign
            solid &= self.area * facing > 0
        self.keep = np.flatnonzero(solid)
        self.hi_u, self.hi_v = hi_u, hi_v

    def edges(self, scale: str) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """[(A, B, C)] for the edge opposite corner i = 0, 1, 2, each (k,) over the kept
        triangles: A u + B v + C >= 0 inside, scaled by the sign of the area ("sign") or
        by 1 / area ("area", so the values are the barycentric weights)."""
        k = self.keep
        area = self.area[k]
        factor = np.sign(area) if scale == "sign" else 1.0 / area
        u, v = [c[k] for c in self.u], [c[k] for c in self.v]
        out = []
        for start, end in ((1, 2), (2, 0), (0, 1)):
            coef_a = -(v[end] - v[start]) * factor
            coef_b = (u[end] - u[start]) * factor
            out.append((coef_a, coef_b, -(coef_a * u[start] + coef_b * v[start])))
        return out

    def spans(self, edges: list[tuple[np.ndarray, np.ndarray, np.ndarray]]):
        """The covered run of pixel centres of every (kept triangle, row) pair.

        Returns:
            (tri, v, u0, u1): per non-empty run, the index into the kept triangles, the
            row, and the first and last covered u (inclusive), int64.
        """
        k = self.keep
        lo_v = self.lo_v[k].astype(np.int64)
        rows = self.hi_v[k].astype(np.int64) - lo_v + 1
        tri = np.repeat(np.arange(k.size), rows)
        v = (lo_v[tri] + np.arange(tri.size) - np.repeat(np.cumsum(rows) - rows, rows)).astype(np.float64)
        first = self.lo_u[k][tri]
        last = self.hi_u[k][tri]
        shut = np.zeros(tri.size, dtype=bool)
        with np.errstate(divide="ignore", invalid="ignore"):
            for coef_a, coef_b, coef_c in edges:
                a, c = coef_a[tri], coef_c[tri]
                bv = coef_b[tri] * v
                rest = bv + c  # the edge function is evaluated as (a * u + b * v) + c, as a per-pixel test would
                root = -rest / a
                rising, falling = a > 0, a < 0
                # A rising edge is passed from ceil(root) on, a falling one up to floor(root).
                # Each candidate is corrected by one where the division rounded across the
                # edge, by the edge function itself (monotone in u: one step each way suffices).
                cand = np.ceil(root)
                np.subtract(cand, 1.0, out=cand, where=rising & ((a * (cand - 1.0) + bv) + c >= 0))
                np.add(cand, 1.0, out=cand, where=rising & ((a * cand + bv) + c < 0))
                np.maximum(first, cand, out=first, where=rising)
                cand = np.floor(root)
                np.add(cand, 1.0, out=cand, where=falling & ((a * (cand + 1.0) + bv) + c >= 0))
                np.subtract(cand, 1.0, out=cand, where=falling & ((a * cand + bv) + c < 0))
                np.minimum(last, cand, out=last, where=falling)
                shut |= (a == 0) & (rest < 0)  # an edge parallel to the rows passes all of a row or none
        run = (last >= first) & ~shut
        return tri[run], v[run].astype(np.int64), first[run].astype(np.int64), last[run].astype(np.int64)


def covered_pixels(
    tri_uv: np.ndarray, shape: tuple[int, int]
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield the pixels whose centres lie in each triangle, in chunks.

    Args:
        tri_uv: (m, 3, 2) float64 triangle corners in canvas pixel coordinates (u, v).
        shape: (height, width) of the canvas; pixels outside it are never yielded.

    Yields:
        (face, u, v, bary): (k,) int64 triangle indices, (k,) int64 u and v, and
        (k, 3) float64 barycentric weights of the pixel centre in that triangle (the
        edge functions scaled by 1 / area; inside: all >= 0).
    """
    tris = _Triangles(tri_uv, shape)
    if tris.keep.size == 0:
        return
    edges = tris.edges("area")
    tri, v, u0, u1 = tris.spans(edges)
    counts = u1 - u0 + 1
    bounds = np.searchsorted(np.cumsum(counts), np.arange(_CHUNK_PIXELS, counts.sum(), _CHUNK_PIXELS))
    for part in np.split(np.arange(tri.size), bounds):
        if part.size == 0:
            continue
        n_k = counts[part]
        run = np.repeat(part, n_k)
        u = u0[run] + np.arange(run.size) - np.repeat(np.cumsum(n_k) - n_k, n_k)
        local = tri[run]
        uf, vf = u.astype(np.float64), v[run].astype(np.float64)
        bary = np.empty((run.size, 3))
        for j, (coef_a, coef_b, coef_c) in enumerate(edges):
            bary[:, j] = coef_a[local] * uf + coef_b[local] * vf + coef_c[local]
        yield tris.keep[local], u, v[run], bary


def coverage_mask(tri_uv: np.ndarray, shape: tuple[int, int], facing: int = 0) -> np.ndarray:
    """(height, width) bool mask of pixels covered by any triangle.

    The edge functions are oriented by the sign of the area (not scaled by it), so a
    pixel is covered when its centre is inside or on the triangle's edges.

    Args:
        tri_uv: (m, 3, 2) triangle corners in canvas pixel coordinates (u, v).
        shape: (height, width) of the canvas.
        facing: 0 draws every triangle; +1 or -1 only those whose signed area
            (b - a) x (c - a) in (u, v) has that sign: back-face culling, since with v
            pointing down a camera-facing triangle of a mesh with outward normals has a
            negative area (and a positive one seen in a mirror).
    """
    h, w = shape
    mask = np.zeros(h * w, dtype=bool)
    tris = _Triangles(tri_uv, shape, facing)
    if tris.keep.size == 0:
        return mask.reshape(h, w)
    _, v, u0, u1 = tris.spans(tris.edges("sign"))
    counts = u1 - u0 + 1
    starts = v * w + u0
    mask[np.repeat(starts - (np.cumsum(counts) - counts), counts) + np.arange(counts.sum())] = True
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
    face, _, bary = _nearest(tri_uv, tri_depth, shape, keep_bary=True)
    return face, bary


def nearest_depth(tri_uv: np.ndarray, tri_depth: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Nearest triangle per pixel and its perspective-correct depth (zbuffer without the weights).

    Returns:
        face: (height, width) int64, index of the nearest triangle or -1.
        z: (height, width) float64, that triangle's depth at the pixel centre (the z the
            z-buffer compared), inf where no triangle covers the pixel.
    """
    face, z, _ = _nearest(tri_uv, tri_depth, shape, keep_bary=False)
    return face, z


def _nearest(
    tri_uv: np.ndarray, tri_depth: np.ndarray, shape: tuple[int, int], keep_bary: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    h, w = shape
    none = np.iinfo(np.int64).max
    best = np.full(h * w, np.inf)
    face_map = np.full(h * w, none, dtype=np.int64)
    bary_map = np.zeros((h * w, 3)) if keep_bary else None
    inv_depth = 1.0 / np.asarray(tri_depth, dtype=np.float64)
    for face, u, v, bary in covered_pixels(tri_uv, shape):
        # Perspective-correct depth: interpolate 1/z linearly in screen space.
        inv = inv_depth[face]
        z = 1.0 / (bary[:, 0] * inv[:, 0] + bary[:, 1] * inv[:, 1] + bary[:, 2] * inv[:, 2])
        pix = v * w + u
        # Per pixel the nearest z and, of equal z, the lowest face index, across chunks
        # (a triangle covers a pixel at most once, so (pixel, face) picks one entry).
        before = best[pix]
        np.minimum.at(best, pix, z)
        tied = z == best[pix]
        face_map[pix[tied & (z < before)]] = none  # a nearer surface than earlier chunks'
        np.minimum.at(face_map, pix[tied], face[tied])
        if bary_map is not None:
            sel = np.flatnonzero(tied)[face[tied] == face_map[pix[tied]]]
            bary_map[pix[sel]] = bary[sel]
    face_map[face_map == none] = -1
    return face_map.reshape(h, w), best.reshape(h, w), None if bary_map is None else bary_map.reshape(h, w, 3)
