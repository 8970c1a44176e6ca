"""The span rasteriser against the definition it implements: a per-pixel edge-function test.

synthgen.core.raster solves each (triangle, row) for its first and last covered pixel
centre instead of testing every pixel of the triangle's box. The reference below is the
brute-force test, written as plainly as possible: pixel (u, v) is covered when all three
edge functions, evaluated as (A * u + B * v) + C in float64, are >= 0. The two must agree
pixel for pixel, including centres exactly on an edge, which the triangles with corners
on pixel centres and half-pixels below produce in numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from synthgen.core import raster
from synthgen.core.raster import coverage_mask, covered_pixels, nearest_depth, zbuffer


def _reference_pixels(tri_uv: np.ndarray, shape: tuple[int, int], scale: str) -> dict[int, set[tuple[int, int]]]:
    """face -> {(u, v)} by testing every pixel of the canvas against every triangle."""
    h, w = shape
    out: dict[int, set[tuple[int, int]]] = {}
    vv, uu = np.mgrid[0:h, 0:w]
    u, v = uu.reshape(-1).astype(np.float64), vv.reshape(-1).astype(np.float64)
    for f, (a, b, c) in enumerate(np.asarray(tri_uv, dtype=np.float64)):
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if abs(area) <= 1e-12:
            continue
        factor = np.sign(area) if scale == "sign" else 1.0 / area
        inside = np.ones(u.size, dtype=bool)
        for p, q in ((b, c), (c, a), (a, b)):
            coef_a = -(q[1] - p[1]) * factor
            coef_b = (q[0] - p[0]) * factor
            coef_c = -(coef_a * p[0] + coef_b * p[1])
            inside &= (coef_a * u + coef_b * v) + coef_c >= 0
        if inside.any():
            out[f] = set(zip(u[inside].astype(int).tolist(), v[inside].astype(int).tolist(), strict=True))
    return out


def _reference_mask(tri_uv: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    mask = np.zeros(shape, dtype=bool)
    for pixels in _reference_pixels(tri_uv, shape, "sign").values():
        for u, v in pixels:
            mask[v, u] = True
    return mask


corner_grids = st.sampled_from([1.0, 2.0, 4.0, None])  # corners on pixel centres, halves, quarters, anywhere


@st.composite
def triangles(draw) -> tuple[np.ndarray, tuple[int, int]]:
    h, w = draw(st.integers(1, 24)), draw(st.integers(1, 24))
    m = draw(st.integers(1, 12))
    grid = draw(corner_grids)
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    if grid is None:
        tri = rng.uniform(-4.0, max(h, w) + 4.0, size=(m, 3, 2))
    else:
        tri = rng.integers(-4 * grid, (max(h, w) + 4) * grid, size=(m, 3, 2)) / grid
    return tri, (h, w)


@settings(max_examples=300, deadline=None)
@given(triangles())
def test_coverage_mask_equals_the_per_pixel_edge_test(case):
    tri, shape = case
    assert np.array_equal(coverage_mask(tri, shape), _reference_mask(tri, shape))


@settings(max_examples=200, deadline=None)
@given(triangles())
def test_covered_pixels_are_each_triangles_pixel_centres_with_their_barycentrics(case):
    tri, shape = case
    got: dict[int, set[tuple[int, int]]] = {}
    for face, u, v, bary in covered_pixels(tri, shape):
        assert (bary >= 0).all()
        assert np.allclose(bary.sum(axis=1), 1.0)
        # The barycentric weights reproduce the pixel centre from the corners.
        corners = tri[face]
        assert np.allclose(np.einsum("kj,kjd->kd", bary, corners), np.stack([u, v], axis=1), atol=1e-6)
        for f, uu, vv in zip(face.tolist(), u.tolist(), v.tolist(), strict=True):
            got.setdefault(f, set()).add((uu, vv))
    assert got == _reference_pixels(tri, shape, "area")


def test_facing_keeps_only_triangles_of_that_winding():
    # Two triangles over disjoint pixels, one of each winding (v points down).
    negative = [[1.0, 1.0], [1.0, 5.0], [5.0, 1.0]]  # (b - a) x (c - a) = 0 * 0 - 4 * 4 < 0
    positive = [[10.0, 1.0], [14.0, 1.0], [10.0, 5.0]]
    tri = np.array([negative, positive])
    both = coverage_mask(tri, (8, 16))
    neg = coverage_mask(tri, (8, 16), facing=-1)
    pos = coverage_mask(tri, (8, 16), facing=1)
    assert np.array_equal(neg, coverage_mask(tri[:1], (8, 16)))
    assert np.array_equal(pos, coverage_mask(tri[1:], (8, 16)))
    assert np.array_equal(neg | pos, both) and not (neg & pos).any()


def test_zbuffer_keeps_the_nearest_triangle_and_breaks_ties_by_the_lowest_index():
    square = np.array([[[0.0, 0.0], [9.0, 0.0], [0.0, 9.0]], [[9.0, 0.0], [9.0, 9.0], [0.0, 9.0]]])
    tri = np.concatenate([square, square, square])  # faces 0-1 far, 2-3 near, 4-5 equally near
    depth = np.repeat([2.0, 1.0, 1.0], 2)[:, None] * np.ones((6, 3))
    face, bary = zbuffer(tri, depth, (10, 10))
    covered = face >= 0
    assert covered.all()
    assert set(np.unique(face).tolist()) == {2, 3}  # never the far copy, never the later tie
    assert np.allclose(bary.sum(axis=-1), 1.0)


@pytest.mark.parametrize("chunk", [2_000_000, 7])
def test_zbuffer_agrees_with_a_per_pixel_depth_test(monkeypatch, chunk):
    monkeypatch.setattr(raster, "_CHUNK_PIXELS", chunk)  # 7: the pixels come in many chunks
    rng = np.random.default_rng(5)
    tri = rng.uniform(-2, 22, size=(30, 3, 2))
    depth = rng.uniform(1.0, 3.0, size=(30, 3))
    face, _ = zbuffer(tri, depth, (20, 20))
    best = np.full((20, 20), np.inf)
    expected = np.full((20, 20), -1)
    for f, pixels in sorted(_reference_pixels(tri, (20, 20), "area").items()):
        a, b, c = tri[f]
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        for u, v in pixels:
            # Barycentrics of the pixel centre, then perspective-correct z.
            w0 = ((b[0] - u) * (c[1] - v) - (b[1] - v) * (c[0] - u)) / area
            w1 = ((c[0] - u) * (a[1] - v) - (c[1] - v) * (a[0] - u)) / area
            z = 1.0 / (w0 / depth[f, 0] + w1 / depth[f, 1] + (1 - w0 - w1) / depth[f, 2])
            if z < best[v, u] - 1e-9:
                best[v, u], expected[v, u] = z, f
    assert np.array_equal(face, expected)
    # nearest_depth: the same faces, and the depth of the nearest surface at each pixel centre.
    near_face, near_z = nearest_depth(tri, depth, (20, 20))
    assert np.array_equal(near_face, expected)
    assert np.array_equal(np.isinf(near_z), expected < 0)
    np.testing.assert_allclose(near_z[expected >= 0], best[expected >= 0], rtol=1e-12)
