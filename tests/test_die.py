from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage

from synthgen.assets.die import DIE_SIZE, build_die


def pips_on_face(die, normal: np.ndarray) -> int:
    """Count the dark blobs in the texture region that the faces looking along `normal` use."""
    tri = die.vertices[die.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    facing = die.faces[n @ normal > np.cos(np.radians(30))]
    uv = die.uv[facing.reshape(-1)]
    h, w = die.texture.shape[:2]
    c0, c1 = int(np.floor(uv[:, 0].min() * w)), int(np.ceil(uv[:, 0].max() * w))
    r0, r1 = int(np.floor((1 - uv[:, 1].max()) * h)), int(np.ceil((1 - uv[:, 1].min()) * h))
    region = die.texture[r0:r1, c0:c1].astype(float).mean(axis=2)
    labels, count = ndimage.label(region < 80)
    sizes = ndimage.sum(np.ones_like(region), labels, range(1, count + 1))
    return int((sizes > 200).sum())


def test_die_pips_run_one_to_six_and_opposite_faces_sum_to_seven():
    die = build_die()
    axes = np.eye(3)
    values = {}
    for i in range(3):
        for sign in (1, -1):
            values[(i, sign)] = pips_on_face(die, sign * axes[i])
    assert sorted(values.values()) == [1, 2, 3, 4, 5, 6]
    for i in range(3):
        assert values[(i, 1)] + values[(i, -1)] == 7


def test_die_is_a_closed_16_mm_rounded_cube():
    die = build_die()
    v, f = die.welded()
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert np.allclose(v.max(axis=0) - v.min(axis=0), DIE_SIZE)
    assert np.allclose((v.max(axis=0) + v.min(axis=0)) / 2, 0, atol=1e-12)
    # rounded: the corners are cut, so the volume is a little below a sharp cube's
    assert 0.95 * DIE_SIZE**3 < mesh.volume < 0.995 * DIE_SIZE**3
    assert np.linalg.norm(v, axis=1).max() < np.sqrt(3) * DIE_SIZE / 2 - 1e-4


def test_die_is_bit_identical_across_builds():
    a, b = build_die(), build_die()
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.texture, b.texture)
