"""Rigid-body geometry in the OpenCV camera convention (docs/architecture.md, "Conventions").

x_cam = R x_model + t; pixel (u, v) is the integer coordinate of a pixel centre;
quaternions are (w, x, y, z), unit, w >= 0. Lengths in metres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "BOX_EDGES",
    "MIRROR_F",
    "NEAR_M",
    "NOT_ZERO_SKEW",
    "PINHOLE_FORM",
    "WINDOW_STEP_PX",
    "augmented_camera",
    "box_corners",
    "check_intrinsics",
    "nearest_rotation",
    "project_points",
    "project_segments",
    "quaternion_to_rotation_matrix",
    "random_rotations",
    "render_window",
    "rotate_poses",
    "rotation_about_optical_axis",
    "rotation_matrix_to_quaternion",
    "transform_points",
]

# Corner i of the box has x = max if bit 0 is set, y = max if bit 1, z = max if bit 2;
# the 12 edges join corners that differ in exactly one bit.
BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1
)
NEAR_M = 1e-3  # segments are cut at z = 1 mm in front of the camera
MIRROR_F = np.diag([-1.0, 1.0, 1.0])  # the image flip u -> -u seen in the camera frame
# A resampled render window grows in steps of this many pixels beyond the image (render_window):
# Mitsuba compiles its kernels once per film size (0.7 s a size, measured), so the sizes a
# scene's rotations ask for stay few (8 for the dice scene: 640x480, up to 15 degrees).
WINDOW_STEP_PX = 32
# The bilinear footprint's slack: OpenCV's warpAffine rounds source positions to 1/32 px.
_FOOTPRINT_SLACK_PX = 1.0 / 64.0


def random_rotations(rng: np.random.Generator, count: int | None = None) -> np.ndarray:
    """Rotations uniform on SO(3) (Haar measure), from uniform unit quaternions.

    A normalised 4D Gaussian is uniform on S^3, and S^3 -> SO(3) preserves uniformity.

    Returns:
        (3, 3) float64 when `count` is None, else (count, 3, 3).
    """
    q = rng.standard_normal((1 if count is None else count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quaternion_to_rotation_matrix(q)
    return R[0] if count is None else R


def quaternion_to_rotation_matrix(q: np.ndarray) -> np.ndarray:
    """(*, 4) quaternions (w, x, y, z) -> (*, 3, 3) rotation matrices; q is normalised first."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must have shape (*, 4), got {q.shape}")
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )  # fmt: skip
    return R.reshape(q.shape[:-1] + (3, 3))


def rotation_matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(*, 3, 3) rotation matrices -> (*, 4) unit quaternions (w, x, y, z) with w >= 0."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (*, 3, 3), got {R.shape}")
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    q[q[:, 0] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 3) model points -> (n, 3) camera points, x_cam = R x + t (metres)."""
    return np.asarray(points, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T + np.asarray(t).reshape(1, 3)


def project_points(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection: (u, v) = (K x)[:2] / (K x)[2], the one place it is written.

    Args:
        points_cam: (..., 3) camera-frame points (z > 0), metres.
        K: (3, 3) intrinsics.

    Returns:
        (..., 2) float64 pixel coordinates (u, v), pixel centres at integers. The float64
        order of operations is fixed (x @ K.T, then one division), so every caller gets
        bit-identical pixels for the same points.
    """
    p = np.asarray(points_cam, dtype=np.float64)
    uvw = p @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


PINHOLE_FORM = "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (pixels)"
NOT_ZERO_SKEW = "not a zero-skew pinhole matrix"


def pinhole_problem(K: np.ndarray) -> str | None:
    """What keeps K from being a zero-skew pinhole `PINHOLE_FORM`, or None when it is one.

    The one intrinsics check: the scene config, both renderers and `check_intrinsics` use it.

    Args:
        K: (3, 3) intrinsics in pixels (anything np.asarray turns into an array).

    Returns:
        "shape (..), not 3x3", "non-finite values", `NOT_ZERO_SKEW` (a skew, K[1, 0] or a last
        row other than [0, 0, 1]), "fx, fy must be > 0", or None.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        return f"shape {K.shape}, not 3x3"
    if not np.all(np.isfinite(K)):
        return "non-finite values"
    if K[0, 1] != 0 or K[1, 0] != 0 or np.any(K[2] != [0, 0, 1]):
        return NOT_ZERO_SKEW
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return "fx, fy must be > 0"
    return None


def check_intrinsics(K: np.ndarray, where: str = "K") -> np.ndarray:
    """K as (3, 3) float64, after `pinhole_problem` finds nothing wrong with it.

    Raises:
        ValueError: f"{where}: {K}: {problem} (expected {PINHOLE_FORM})".
    """
    K = np.asarray(K, dtype=np.float64)
    problem = pinhole_problem(K)
    if problem is not None:
        raise ValueError(f"{where}: {K.tolist()}: {problem} (expected {PINHOLE_FORM})")
    return K


def rotation_about_optical_axis(angle_deg: float) -> np.ndarray:
    """Rz(a) = [[cos a, -sin a, 0], [sin a, cos a, 0], [0, 0, 1]], (3, 3) float64 (a in degrees)."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def augmented_camera(
    K: np.ndarray,
    rotate_deg: float = 0.0,
    shift_px: tuple[int, int] = (0, 0),
    flip: bool = False,
    width: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The geometry of the pose-exact 2D augmentation: flip, then in-plane rotation, then shift.

    The one computation of the augmented camera: the sampler's min_in_view re-check
    (synthgen.scene.sampler) and the image warp (synthgen.finish.composite) both call it.
    Flip: u' = W - 1 - u, i.e. the camera sees F X (F = MIRROR_F) through K_f = Fl K F.
    Rotation by a = rotate_deg: X' = Rz(a) X (rotation_about_optical_axis), K unchanged,
    pixels move by K_f Rz K_f^-1. Shift (dx, dy): content and (cx, cy) move by (dx, dy).

    Args:
        K: (3, 3) intrinsics of the render.
        rotate_deg: in-plane rotation, degrees (content turns clockwise on screen for a > 0).
        shift_px: (dx, dy) integer pixels.
        flip: mirror the image left-right (only for mirror-symmetric objects).
        width: image width in pixels; needed only for the flip.

    Returns:
        M: (3, 3) pixel map of image content, p_new ~ M p_old (M = T K_f Rz K_f^-1 Fl).
        K_new: (3, 3) intrinsics of the augmented image (T K_f).
        Rz: (3, 3) camera-frame rotation; poses become R' = Rz R, t' = Rz t (after the
            flip's R' = F R S, t' = F t when flip).

    Raises:
        ValueError: K not 3x3, a non-integer shift, or a flip without the width.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    dx, dy = shift_px
    if float(dx) != int(dx) or float(dy) != int(dy):
        raise ValueError(f"shift_px must be integers (exact, no resampling), got {tuple(shift_px)}")
    dx, dy = int(dx), int(dy)
    if flip:
        if width is None:
            raise ValueError("augmented_camera: flip needs the image width (u' = width - 1 - u)")
        Fl = np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        K_f = Fl @ K @ MIRROR_F
    else:
        Fl, K_f = np.eye(3), K.copy()
    Rz = rotation_about_optical_axis(rotate_deg)
    T = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])
    M = T @ K_f @ Rz @ np.linalg.inv(K_f) @ Fl
    return M, T @ K_f, Rz


def render_window(
    K: np.ndarray,
    size: tuple[int, int],
    rotate_deg: float = 0.0,
    shift_px: tuple[int, int] = (0, 0),
    flip: bool = False,
    step: int = WINDOW_STEP_PX,
) -> tuple[int, int, int, int]:
    """The pixels a render must cover so that the augmented image has colour everywhere.

    The final image's pixel centres (0..W-1, 0..H-1) are mapped back by the inverse of
    augmented_camera's content map M. Without a rotation they land on integer pixels of a
    W x H window moved by the shift (flipped with the flip): rendered there, the warp is a
    copy and the render costs what the unaugmented image costs. With a rotation the warp
    samples bilinearly, so the window is the bounding box of the preimage plus the one
    pixel right of and below each sample it reads, grown by whole `step`s beyond
    (W, H) (centred on the preimage), so that a scene asks for few distinct sizes.

    Args:
        K: (3, 3) intrinsics of the unaugmented image. size: (W, H) of the image.
        rotate_deg, shift_px, flip: the augmentation, as augmented_camera takes them.
        step: pixels by which a resampled window's width and height differ from W and H.

    Returns:
        (x0, y0, width, height): the window's top-left pixel in the unaugmented image's
        pixel grid and its size. A camera with K's principal point moved by (-x0, -y0)
        and that size sees exactly those pixels (a translation of the pixel grid).

    Raises:
        ValueError: as augmented_camera; a step < 1.
    """
    if step < 1:
        raise ValueError(f"render_window: step must be >= 1, got {step}")
    w, h = int(size[0]), int(size[1])
    M, _, _ = augmented_camera(K, rotate_deg, shift_px, flip, w)
    corners = np.array([[0.0, w - 1.0, 0.0, w - 1.0], [0.0, 0.0, h - 1.0, h - 1.0], [1.0, 1.0, 1.0, 1.0]])
    source = np.linalg.solve(M, corners)
    source = source[:2] / source[2]  # M is affine (last row 0, 0, 1): a division by 1
    if not rotate_deg:  # integer preimage (M is a pixel move); rint takes off K K^-1's rounding
        x0, y0 = (int(np.rint(source[c].min())) for c in (0, 1))
        return x0, y0, w, h
    lo = np.floor(source.min(axis=1) - _FOOTPRINT_SLACK_PX).astype(int)
    hi = np.floor(source.max(axis=1) + _FOOTPRINT_SLACK_PX).astype(int) + 1  # bilinear reads floor(p) + 1
    out = []
    for c, full in ((0, w), (1, h)):
        need = int(hi[c] - lo[c] + 1)
        span = full + step * int(np.ceil((need - full) / step))
        out.append((int(lo[c]) - (span - need) // 2, span))
    (x0, width), (y0, height) = out
    return x0, y0, width, height


def rotate_poses(Rz: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses after the camera-frame rotation Rz: R' = Rz R, t' = Rz t.

    Args:
        Rz: (3, 3). R: (3, 3) or (n, 3, 3). t: (3,) or (n, 3), metres.
    """
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    return Rz @ R, t @ Rz.T


def box_corners(lo: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(8, 3) float64 corners of the axis-aligned box [lo, lo + size].

    Corner i takes max x if bit 0 of i is set, max y if bit 1, max z if bit 2 (see BOX_EDGES).
    """
    bits = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1
    return np.asarray(lo, dtype=np.float64) + bits * np.asarray(size, dtype=np.float64)


def _clip_near(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The part of 3D segment pq with z >= NEAR_M (camera frame), or None."""
    if p[2] < NEAR_M and q[2] < NEAR_M:
        return None
    if p[2] < NEAR_M:
        p = p + (q - p) * (NEAR_M - p[2]) / (q[2] - p[2])
    elif q[2] < NEAR_M:
        q = q + (p - q) * (NEAR_M - q[2]) / (p[2] - q[2])
    return p, q


def _clip_rect(a: np.ndarray, b: np.ndarray, width: float, height: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Liang-Barsky: the part of 2D segment ab inside [0, width] x [0, height], or None."""
    d = b - a
    t0, t1 = 0.0, 1.0
    for p, q in ((-d[0], a[0]), (d[0], width - a[0]), (-d[1], a[1]), (d[1], height - a[1])):
        if p == 0:
            if q < 0:
                return None
            continue
        r = q / p
        if p < 0:
            t0 = max(t0, r)
        else:
            t1 = min(t1, r)
        if t0 > t1:
            return None
    return a + t0 * d, a + t1 * d


def project_segments(points_cam: np.ndarray, pairs: Sequence[tuple[int, int]], K: np.ndarray, scale: float,
                 size: tuple[int, int]) -> list[tuple[tuple[float, float], tuple[float, float]] | None]:  # fmt: skip
    """Camera-frame segments -> tile-pixel segments, clipped at the near plane and the tile; None if hidden.

    A pixel centre (u, v) of the image lands on (u + 0.5) * scale - 0.5 in the tile.
    """
    out = []
    for i, j in pairs:
        cut = _clip_near(points_cam[i], points_cam[j])
        if cut is None:
            out.append(None)
            continue
        uv = (project_points(np.stack(cut), K) + 0.5) * scale - 0.5
        seg = _clip_rect(uv[0], uv[1], size[0] - 1, size[1] - 1)
        out.append(None if seg is None else (tuple(seg[0]), tuple(seg[1])))
    return out


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The proper rotation nearest to a 3x3 matrix in the Frobenius norm (orthogonal Procrustes).

    With M = U S V^T (SVD), the nearest rotation is U diag(1, 1, det(U V^T)) V^T; the sign
    keeps det +1, so a near-rotation is corrected and never mirrored.

    Args:
        M: (3, 3) or (n, 3, 3) float, e.g. a rotation whose entries were rounded.

    Returns:
        float64 of M's shape, orthonormal with det +1.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape[-2:] != (3, 3):
        raise ValueError(f"M must be (..., 3, 3), got {M.shape}")
    U, _, Vt = np.linalg.svd(M)
    D = np.ones(M.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt
