from __future__ import annotations

import numpy as np

from synthgen.finish.annotate import annotate_instances

K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
SQUARE_V = np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0]])
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])
EYE = np.eye(3)


def square_pixels(t, width=100, height=80):
    """Pixel centres (u, v) covered by SQUARE at translation t, by hand: a 20 cm square at
    depth z spans 100 * 0.2 / z pixels, centred on the projection of t."""
    z = t[2]
    cu, cv = 49.5 + 100 * t[0] / z, 39.5 + 100 * t[1] / z
    half = 100 * 0.1 / z
    u = np.arange(int(np.ceil(cu - half)), int(np.floor(cu + half)) + 1)
    v = np.arange(int(np.ceil(cv - half)), int(np.floor(cv + half)) + 1)
    return u, v


def test_unoccluded_truncated_instance_counts_match_a_hand_computation():
    t = np.array([-0.5, 0.0, 1.0])  # centre at u = -0.5: half the square is left of the image
    u, v = square_pixels(t)
    ids = np.zeros((80, 100), np.uint16)
    inside_u = u[(u >= 0) & (u < 100)]
    ids[np.ix_(v, inside_u)] = 1
    depth = (ids > 0).astype(np.float32)
    (a,) = annotate_instances(ids, depth, [(1, SQUARE_V, SQUARE_F, False, EYE, t)], K)
    assert a.px_count_all == len(u) * len(v) == 20 * 20
    assert a.px_count_visib == a.px_count_valid == len(inside_u) * len(v)
    assert a.visib_fract == a.in_view_fract == len(inside_u) / len(u)
    assert a.bbox_obj == (int(u[0]), int(v[0]), len(u), len(v)) and a.bbox_obj[0] < 0
    assert a.bbox_visib == (0, int(v[0]), len(inside_u), len(v))
    assert a.mask.sum() == a.px_count_visib


def test_occluded_instance_loses_only_the_covered_pixels():
    back_t, front_t = np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.0, 0.5])
    bu, bv = square_pixels(back_t)
    fu, fv = square_pixels(front_t)
    ids = np.zeros((80, 100), np.uint16)
    ids[np.ix_(bv, bu)] = 1
    ids[np.ix_(fv[(fv >= 0) & (fv < 80)], fu[(fu >= 0) & (fu < 100)])] = 2  # nearer, drawn over
    depth = (ids > 0).astype(np.float32)
    objects = [(1, SQUARE_V, SQUARE_F, False, EYE, back_t), (2, SQUARE_V, SQUARE_F, False, EYE, front_t)]
    back, front = annotate_instances(ids, depth, objects, K)
    covered = (ids[np.ix_(bv, bu)] == 2).sum()
    assert back.px_count_all == len(bu) * len(bv)
    assert back.px_count_visib == back.px_count_all - covered > 0
    assert back.in_view_fract == 1.0 and back.visib_fract < 1.0
    assert front.px_count_visib == (ids == 2).sum()
    assert (back.mask_visib & front.mask_visib).sum() == 0


def test_visible_mask_never_leaves_the_full_silhouette():
    t = np.array([0.0, 0.0, 1.0])
    ids = np.ones((80, 100), np.uint16)  # a renderer claiming every pixel for instance 1
    (a,) = annotate_instances(ids, np.ones((80, 100), np.float32), [(1, SQUARE_V, SQUARE_F, False, EYE, t)], K)
    assert a.px_count_visib == a.px_count_all == 20 * 20
    assert a.visib_fract == 1.0
