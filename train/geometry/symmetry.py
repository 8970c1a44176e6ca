"""Rotation diagnostics: geodesic errors, a shape's rotation symmetries, errors modulo them, the die's top face.

What the pose network learned about rotation, beside the field's metrics (train.evaluation.metrics): the true
rotation error, the error modulo the rotations that leave the bare shape unchanged (a die is a cube:
its 24 rotations give the same silhouette and geometry; only the pips tell them apart), and, for a
cube-like class, whether the face turned toward the camera is the right one.

Conventions (docs/architecture.md, "Conventions"): R maps model to camera coordinates, x_cam = R x + t,
t in metres; a symmetry S is a model-frame rotation, so R_gt @ S is a pose of the shape equivalent to
R_gt. Rotations are (..., 3, 3) float arrays; angles are degrees.
"""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "CUBE_GROUP_ORDER",
    "FACE_NAMES",
    "class_rotation_group",
    "cube_rotations",
    "dedupe_rotations",
    "face_toward_camera",
    "geodesic_deg",
    "geometric_symmetries",
    "object_rotation_group",
    "rotation_error_modulo",
]

CUBE_GROUP_ORDER = 24  # rotations of a cube; a class with a group this large is "cube-like" (face diagnostic)
FACE_NAMES = ("+x", "-x", "+y", "-y", "+z", "-z")  # face_toward_camera's index -> object-frame axis
_FACE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)
DEDUPE_DEG = 5.0  # rotations closer than this are one element (listed continuous symmetries are 10 deg apart)
SCREEN_POINTS = 1000  # points of the quick screen of a candidate symmetry
SCREEN_FACTOR = 2.0  # a screened mean this many tolerances away rejects a candidate at once
DISTINCT_EIGEN_REL = 0.02  # inertia eigenvalues closer than this (relative) leave the principal axes undefined


def geodesic_deg(R_a: Any, R_b: Any) -> np.ndarray | float:
    """Geodesic angle between rotations: the angle of R_a^T R_b, degrees in [0, 180].

    Args:
        R_a, R_b: (..., 3, 3) float rotations, broadcast against each other.

    Returns:
        A float for single rotations, else a (...) float64 array. The cosine is clipped to [-1, 1],
        so rounding never gives NaN.
    """
    R_a = np.asarray(R_a, np.float64)
    R_b = np.asarray(R_b, np.float64)
    if R_a.shape[-2:] != (3, 3) or R_b.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be (..., 3, 3), got {R_a.shape} and {R_b.shape}")
    # trace(R_a^T R_b) = sum_ij R_a[ij] R_b[ij]
    cos = (np.einsum("...ij,...ij->...", R_a, R_b) - 1.0) / 2.0
    deg = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return float(deg) if np.ndim(deg) == 0 else deg


def cube_rotations() -> np.ndarray:
    """(24, 3, 3) float64: the signed permutation matrices with det +1 (the cube's rotation group), identity first."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return np.stack(out)


def dedupe_rotations(rotations: Any, tol_deg: float = DEDUPE_DEG) -> np.ndarray:
    """(G, 3, 3): `rotations` ((N, 3, 3)) with every rotation within `tol_deg` of an earlier one dropped; order kept."""
    kept: list[np.ndarray] = []
    for R in np.asarray(rotations, np.float64).reshape(-1, 3, 3):
        if not kept or np.min(geodesic_deg(np.stack(kept), R)) >= tol_deg:
            kept.append(R)
    return np.stack(kept) if kept else np.zeros((0, 3, 3))


def _principal_axes(centred: np.ndarray) -> np.ndarray | None:
    """(3, 3) rotation whose columns are the principal axes of the points, None when two eigenvalues coincide."""
    evals, evecs = np.linalg.eigh(centred.T @ centred / len(centred))
    scale = max(float(evals[-1]), 1e-30)
    if np.min(np.diff(evals)) < DISTINCT_EIGEN_REL * scale:
        return None
    if np.linalg.det(evecs) < 0:
        evecs[:, 2] *= -1.0
    return evecs


def geometric_symmetries(points: Any, diameter: float, tol_fraction: float = 0.01) -> np.ndarray:
    """The rotation symmetries of a bare shape (geometry only; textures and colours ignored), from its points.

    Candidates: the 24 cube rotations (:func:`cube_rotations`) in the model frame, plus the same 24
    expressed in the frame of the points' principal axes when the three inertia eigenvalues are
    distinct (an object whose symmetry axes are not the model axes). A candidate S is kept when the
    symmetric mean nearest-neighbour distance between the points and the points rotated by S about
    their centroid, (mean_p d(p, S P) + mean_p d(S p, P)) / 2 (scipy cKDTree), is below the
    tolerance max(``tol_fraction * diameter``, the points' own spacing), the spacing being the mean
    distance from a point to its nearest other point. The spacing floor is the sampling noise: the
    rotated points are another sampling of the same surface, which for a true symmetry of Poisson-disk
    points (synthgen.assets.measure.sample_model_points) lies about 0.6 spacings away, whatever M;
    the die's 24 rotations pass at M = 500 as at 10,000, while the toy animals' nearest non-symmetry
    stays above 1.3 spacings (and above 3 % of the diameter). Kept rotations closer than
    :data:`DEDUPE_DEG` are one.

    Args:
        points: (M, 3) float surface points (the trainer's model points), metres.
        diameter: the object's diameter, metres (> 0).
        tol_fraction: tolerance as a fraction of the diameter.

    Returns:
        (G, 3, 3) float64 model-frame rotations, identity first; G = 24 for a cube, 1 for a shape
        without rotation symmetry.

    Raises:
        ValueError: on a bad shape or a non-positive diameter or tolerance.
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4:
        raise ValueError(f"points must be (M, 3) with M >= 4, got {pts.shape}")
    if not diameter > 0 or not tol_fraction > 0:
        raise ValueError(f"diameter and tol_fraction must be > 0, got {diameter} and {tol_fraction}")
    centred = pts - pts.mean(axis=0)
    cube = cube_rotations()
    candidates = [cube]
    axes = _principal_axes(centred)
    if axes is not None:
        candidates.append(axes @ cube @ axes.T)  # a cube rotation about the principal axes, in model coordinates
    tree = cKDTree(centred)
    spacing = float(tree.query(centred, k=2)[0][:, 1].mean())
    tol = max(tol_fraction * float(diameter), spacing)
    kept = [np.eye(3)]
    for S in np.concatenate(candidates):
        if _symmetric_nn_distance(tree, centred @ S.T, centred, tol) < tol:
            kept.append(S)
    return dedupe_rotations(np.stack(kept))


def _symmetric_nn_distance(tree: cKDTree, moved: np.ndarray, points: np.ndarray, tol: float) -> float:
    """(mean_p d(moved_p, points) + mean_p d(points_p, moved)) / 2, `tree` being built on `points`.

    A candidate far from a symmetry is screened out first: on every k-th moved point (at most
    :data:`SCREEN_POINTS`), distances capped at 2 * :data:`SCREEN_FACTOR` * `tol` (a bounded query is
    several times faster than a full one); a capped mean (a lower bound of the screened points' true mean) of at least
    :data:`SCREEN_FACTOR` * `tol` is returned as it is. Otherwise the exact mean over all points.
    """
    step = max(1, len(moved) // SCREEN_POINTS)
    cap = 2.0 * SCREEN_FACTOR * tol
    screen = float(np.minimum(tree.query(moved[::step], k=1, distance_upper_bound=cap)[0], cap).mean())
    if screen >= SCREEN_FACTOR * tol:
        return screen
    back = cKDTree(moved).query(points, k=1)[0]
    return float(0.5 * (tree.query(moved, k=1)[0].mean() + back.mean()))


def class_rotation_group(listed: Any, geometric: Any) -> np.ndarray:
    """(G, 3, 3): identity, the rotation parts of a class's listed symmetries, and its geometric group, deduped.

    Args:
        listed: (S, 4, 4) or (S, 3, 3) model-frame symmetries from models_info
            (train.data.objects.ObjectClass.symmetries; may be empty).
        geometric: (G, 3, 3) rotations from :func:`geometric_symmetries`.

    Note: the union of two groups need not be closed under composition; it is the set of equivalent
    poses this diagnostic allows, not a group in the strict sense.
    """
    listed = np.asarray(listed, np.float64)
    parts = [np.eye(3)[None]]
    if listed.size:
        parts.append(listed[:, :3, :3])
    geometric = np.asarray(geometric, np.float64)
    if geometric.size:
        parts.append(geometric.reshape(-1, 3, 3))
    return dedupe_rotations(np.concatenate(parts))


def rotation_error_modulo(R_est: Any, R_gt: Any, group: Sequence[Any] | np.ndarray) -> float:
    """min over S in `group` of :func:`geodesic_deg` (R_est, R_gt @ S): the error up to an equivalent pose, degrees.

    Args:
        R_est, R_gt: (3, 3) float rotations, model -> camera.
        group: (G, 3, 3) model-frame rotations (identity included or not; an empty group means {identity}).
    """
    R_est = np.asarray(R_est, np.float64)
    R_gt = np.asarray(R_gt, np.float64)
    G = np.asarray(group, np.float64).reshape(-1, 3, 3)
    if len(G) == 0:
        G = np.eye(3)[None]
    return float(np.min(geodesic_deg(R_est[None], R_gt[None] @ G)))


def face_toward_camera(R: Any, t: Any) -> int:
    """Index 0..5 of the object-frame face (+x, -x, +y, -y, +z, -z; :data:`FACE_NAMES`) turned most toward the camera.

    The face whose camera-frame normal R n has the largest dot product with the direction from the
    object to the camera, -t / |t|.

    Args:
        R: (3, 3) float rotation, model -> camera. t: (3,) float translation, metres (t != 0).

    Raises:
        ValueError: on a bad shape or t = 0.
    """
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"R must be 3x3 and t (3,), got {R.shape} and {t.shape}")
    norm = np.linalg.norm(t)
    if norm == 0:
        raise ValueError("t must not be zero (the camera is at the object's origin)")
    normals_cam = _FACE_NORMALS @ R.T  # (6, 3): R n for each face
    return int(np.argmax(normals_cam @ (-t / norm)))


_GROUPS: dict[tuple[int, float, str], np.ndarray] = {}


def object_rotation_group(obj: Any) -> np.ndarray:
    """(G, 3, 3) a class's rotation group, identity first: its listed symmetries and its bare shape's.

    :func:`class_rotation_group` of `obj.symmetries` (models_info, (S, 4, 4)) and of
    :func:`geometric_symmetries` of `obj.points` (metres) with `obj.diameter`; `obj` is a
    train.data.objects.ObjectClass. Computed once per class and set of points in a process (a validation
    during training asks again and again); the die gives 24, an animal toy 1.
    """
    digest = hashlib.sha1(np.ascontiguousarray(obj.points).tobytes())
    digest.update(np.ascontiguousarray(obj.symmetries, np.float64).tobytes())
    key = (obj.obj_id, float(obj.diameter), digest.hexdigest())
    if key not in _GROUPS:
        geometric = geometric_symmetries(obj.points, obj.diameter)
        _GROUPS[key] = class_rotation_group(obj.symmetries, geometric)
    return _GROUPS[key]
