from __future__ import annotations

import cv2
import numpy as np
import trimesh

from synthgen.assets.die import build_die
from synthgen.core.geometry import random_rotations
from synthgen.core.raster import coverage_mask
from synthgen.core.silhouette import silhouette


def test_square_covers_exactly_the_pixel_centres_inside_it():
    # Corners at half-pixel positions: the square [1.5, 5.5] x [2.5, 4.5] holds centres u=2..5, v=3..4.
    a, b, c, d = [1.5, 2.5], [5.5, 2.5], [5.5, 4.5], [1.5, 4.5]
    tri = np.array([[a, b, c], [a, c, d]])
    mask = coverage_mask(tri, (8, 8))
    expected = np.zeros((8, 8), bool)
    expected[3:5, 2:6] = True
    assert np.array_equal(mask, expected)


def test_sphere_silhouette_matches_the_analytic_disk(K_vga):
    # A sphere of radius r at depth z on the optical axis projects to a disk of radius f r / sqrt(z^2 - r^2).
    sphere = trimesh.creation.icosphere(6, 0.05)
    sil = silhouette(sphere.vertices, sphere.faces, np.eye(3), [0, 0, 0.4], K_vga, (640, 480), closed=True)
    radius_px = 600 * 0.05 / np.sqrt(0.4**2 - 0.05**2)
    assert abs(sil.px_count_all / (np.pi * radius_px**2) - 1) < 0.01


def test_in_view_fract_counts_the_part_outside_the_image(K_vga):
    # A flat square facing the camera, centred on the left image edge: half of it is outside.
    half = 0.05
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    z = 1.0
    x_edge = (-0.5 - 319.5) * z / 600  # the image's left border, in metres at depth z
    sil = silhouette(v, f, np.eye(3), [x_edge, 0, z], K_vga, (640, 480))
    side = 600 * 2 * half / z
    assert abs(sil.px_count_all - side**2) <= 2 * side + 1
    assert abs(sil.in_view_fract - 0.5) < 0.02
    x, _, w, _ = sil.bbox()
    assert x < 0 and w == sil.mask.any(axis=0).sum() == round(side)
    assert sil.image_mask().shape == (480, 640)


def test_culling_back_faces_of_a_closed_mesh_changes_nothing(K_vga):
    die = build_die()
    v, f = die.welded()
    for R in random_rotations(np.random.default_rng(3), 5):
        full = silhouette(v, f, R, [0.01, -0.005, 0.06], K_vga, (640, 480))
        culled = silhouette(v, f, R, [0.01, -0.005, 0.06], K_vga, (640, 480), closed=True)
        assert np.array_equal(full.mask, culled.mask)


def test_silhouette_agrees_with_opencv_polygon_fill(K_vga):
    die = build_die()
    v, f = die.welded()
    R = random_rotations(np.random.default_rng(4))
    t = np.array([0.0, 0.0, 0.08])
    sil = silhouette(v, f, R, t, K_vga, (640, 480))
    uv = (v @ R.T + t) @ K_vga.T
    uv = uv[:, :2] / uv[:, 2:]
    reference = np.zeros((480, 640), np.uint8)
    for tri in uv[f]:
        cv2.fillConvexPoly(reference, np.round(tri * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    ours = sil.image_mask()
    ref = reference > 0
    iou = (ours & ref).sum() / (ours | ref).sum()
    # OpenCV also paints pixels its edges merely touch: the masks differ only on the rim.
    assert iou > 0.97
    rim = cv2.dilate(reference, np.ones((3, 3), np.uint8)) > 0
    assert not (ours & ~rim).any()
    assert not (ref & ~(cv2.dilate(ours.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)).any()


def test_a_repeated_silhouette_is_reused_by_content_and_read_only(K_vga):
    die = build_die()
    v, f = die.welded()
    R = random_rotations(np.random.default_rng(9))
    first = silhouette(v, f, R, [0.0, 0.0, 0.08], K_vga, (640, 480), closed=True, keep=True)
    copies = (v.copy(), f.copy(), R.copy(), np.array([0.0, 0.0, 0.08]), K_vga.copy())
    again = silhouette(*copies, (640, 480), closed=True, keep=True)
    assert again is first  # equal arguments, other arrays: the kept silhouette
    assert not first.mask.flags.writeable
    moved = silhouette(v, f, R, [0.0, 0.0, 0.0801], K_vga, (640, 480), closed=True, keep=True)
    assert moved is not first and moved.px_count_all < first.px_count_all
    other_size = silhouette(v, f, R, [0.0, 0.0, 0.08], K_vga, (320, 240), closed=True, keep=True)
    assert other_size is not first and other_size.image_size == (320, 240)
    unkept = silhouette(v, f, R, [0.0, 0.0, 0.08], K_vga, (640, 480), closed=True)
    assert unkept is not first and np.array_equal(unkept.mask, first.mask) and unkept.mask.flags.writeable
