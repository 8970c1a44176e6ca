"""Background compositing and pose-exact 2D augmentation of a RenderResult.

Order of operations for one sample (docs/architecture.md, "Conventions": renderers work
in linear light, the conversion to sRGB happens once):

    camera, window = render_camera(spec.camera, aug)       # the render covers the final preimage
    result = renderer.render(replace(spec, camera=camera))
    result, K_new, Rz = warp_render(result, K, aug, meshes=meshes, window=window)  # rgb, alpha, ids, depth
    R_new, t_new = warp_pose(R, t, Rz)                     # per object: R' = Rz R, t' = Rz t
    result, _ = expose_render(result, spec.exposure)       # synthgen.finish.exposure: rgb only
    linear = composite(result.rgb, result.alpha, background_srgb)
    image = augment_colour(linear, aug)                    # -> sRGB uint8, the one conversion

The augmented camera (M, K_new, Rz) is computed by synthgen.core.geometry.augmented_camera,
the same function the sampler's min_in_view re-check calls, so the two never disagree.

Geometry (OpenCV camera, pixel centres at integer coordinates, x_cam = R x + t):

- Flip (aug.flip): the image is mirrored left-right, u' = W - 1 - u. It equals the
  camera seeing the mirrored scene F X, F = diag(-1, 1, 1), through K_f = Fl K F
  (cx' = W - 1 - cx). A mirrored object is again a rigid object only if the object is
  mirror-symmetric: with S its symmetry plane's reflection in the model frame (S m lies
  on the model whenever m does; e.g. the x-z plane, S = diag(1, -1, 1)),
  F (R m + t) = (F R S)(S m) + F t, so the pose becomes R' = F R S (det +1), t' = F t.
  Scene files refuse `augmentation.flip: true` (synthgen.scene.config): no class
  declares its mirror plane, so the sampler never flips; warp_render and warp_pose
  implement the flip for callers that know their objects' planes.
- In-plane rotation (aug.rotate_deg = a, degrees): camera coordinates become
  X' = Rz(a) X with Rz(a) = [[cos a, -sin a, 0], [sin a, cos a, 0], [0, 0, 1]]
  (the camera rolls by -a about its optical axis), so R' = Rz R, t' = Rz t, K is
  unchanged and pixels move by H = K Rz K^-1 (exact for any K, fx != fy included;
  affine, as Rz keeps the optical axis). Sign: with fx = fy, a point at (cx + r, cy)
  moves to (cx + r cos a, cy + r sin a): for a > 0 the content turns from +u towards +v,
  i.e. CLOCKWISE as an image is displayed (v down). Depth z is unchanged.
- Shift (aug.shift_px = (dx, dy), integers): content moves by (dx, dy) pixels and
  cx += dx, cy += dy; poses and depth unchanged.

Applied in that order (flip, rotate about the flipped principal point, shift), the image
map is T H Fl and the camera-frame map Rz F; the rgb/alpha are resampled once.

Render window (docs/architecture.md, "Render window"): the final image's pixels come from
pixels of the unaugmented camera's grid that may lie outside its W x H frame. render_camera
gives the camera that sees them all (K with the principal point moved into the window, the
window's size: a translation of the pixel grid); warp_render takes that render with its
window and maps window pixel (i, j), the unaugmented image's (x0 + i, y0 + j), through
T H Fl. K_new depends on K and the augmentation alone.

Ids and depth under a rotation: no resampling of an id map is exact. Nearest-neighbour
takes, for each output pixel centre, the id of the nearest source pixel centre, so along
every silhouette edge it drops about as many of the exact silhouette's pixels as it adds
(measured on the dice scene: 16-26 pixels per die, all four sides, visib_fract 0.987-0.993
for a die alone in view). Given the posed meshes (`meshes`), warp_render therefore
rasterises ids and depth afresh in the warped camera (synthgen.core.raster.nearest_depth: the
triangles, pixel-centre rule and front-face culling of synthgen.core.silhouette), so the
visible mask of an unoccluded object is its silhouette, as with an unwarped render.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from synthgen.core.colour import adjust_hsv, linear_to_srgb, quantise, spread_channels, srgb_to_linear
from synthgen.core.geometry import (
    MIRROR_F,
    augmented_camera,
    project_points,
    render_window,
    rotate_poses,
    transform_points,
)
from synthgen.core.raster import nearest_depth, signed_areas
from synthgen.scene.spec import AugmentSpec, CameraSpec, RenderResult

__all__ = [
    "MIRROR_F",
    "MIRROR_XZ",
    "WarpMesh",
    "augment_colour",
    "composite",
    "flip_pose",
    "render_camera",
    "warp_matrix",
    "warp_pose",
    "warp_render",
]

MIRROR_XZ = np.diag([1.0, -1.0, 1.0])  # reflection in the model's x-z plane (y -> -y)

# One object of a render, for warp_render's exact ids and depth: (instance_id, vertices
# (n, 3) metres, faces (m, 3) int, closed (watertight, outward normals), R (3, 3), t (3,)),
# the pose in the camera the render was made with (x_cam = R x + t), as annotate_instances
# takes them (there in the final camera).
WarpMesh = tuple[int, np.ndarray, np.ndarray, bool, np.ndarray, np.ndarray]

# Rec. 709 / sRGB luma weights, used for the grey of contrast and of the luma blend.
_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)


# --------------------------------------------------------------------------- compositing


def composite(rgb: np.ndarray, alpha: np.ndarray, background_srgb: np.ndarray) -> np.ndarray:
    """Put premultiplied linear rgb over an sRGB background: out = rgb + (1 - alpha) * linear(bg).

    Args:
        rgb: (H, W, 3) float32 linear light, premultiplied by alpha.
        alpha: (H, W) float32 coverage in [0, 1].
        background_srgb: (H, W, 3) uint8 sRGB.

    Returns:
        (H, W, 3) float32 linear light (a half-covered pixel is the average of object and
        background, in linear light).
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    alpha = np.asarray(alpha, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got {rgb.shape}")
    if alpha.shape != rgb.shape[:2]:
        raise ValueError(f"alpha must be {rgb.shape[:2]}, got {alpha.shape}")
    if background_srgb.shape != rgb.shape or background_srgb.dtype != np.uint8:
        raise ValueError(f"background must be uint8 {rgb.shape}, got {background_srgb.dtype} {background_srgb.shape}")
    out = srgb_to_linear(background_srgb)  # a new array: the rest works in place
    out *= spread_channels(1.0 - np.clip(alpha, 0.0, 1.0))
    out += rgb
    return out


# --------------------------------------------------------------------------- poses


def flip_pose(R: np.ndarray, t: np.ndarray, S: np.ndarray = MIRROR_XZ) -> tuple[np.ndarray, np.ndarray]:
    """Pose of a mirror-symmetric object in the left-right flipped image: R' = F R S, t' = F t.

    Args:
        R: (3, 3) or (n, 3, 3). t: (3,) or (n, 3), metres.
        S: (3, 3) the object's symmetry-plane reflection in the model frame (det -1).

    Raises:
        ValueError: when S is not a reflection (orthogonal with det -1).
    """
    S = np.asarray(S, dtype=np.float64)
    if S.shape != (3, 3) or not np.allclose(S @ S.T, np.eye(3), atol=1e-9) or np.linalg.det(S) > 0:
        raise ValueError(f"mirror plane S must be a 3x3 reflection (orthogonal, det -1), got {S.tolist()}")
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    return MIRROR_F @ R @ S, t @ MIRROR_F


def warp_pose(
    R: np.ndarray, t: np.ndarray, Rz: np.ndarray, flip: bool = False, S: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A pose after warp_render's geometry: R' = Rz F R S, t' = Rz F t (flip), else Rz R, Rz t.

    Args:
        R: (3, 3) or (n, 3, 3). t: (3,) or (n, 3), metres, x_cam = R x + t.
        Rz: (3, 3) the camera-frame rotation returned by warp_render.
        flip: whether the image was flipped (aug.flip).
        S: (3, 3) the object's mirror-plane reflection (model frame); needed with flip.

    Raises:
        ValueError: flip without the object's mirror plane S.
    """
    if flip:
        if S is None:
            raise ValueError("flip needs the object's mirror-symmetry plane S (the class is not mirror-symmetric?)")
        R, t = flip_pose(R, t, S)
    return rotate_poses(Rz, R, t)


# --------------------------------------------------------------------------- image warp


def warp_matrix(K: np.ndarray, size: tuple[int, int], aug: AugmentSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The geometry of an AugmentSpec, without touching pixels (core.geometry.augmented_camera).

    Args:
        K: (3, 3) intrinsics. size: (width, height). aug: flip, rotate_deg, shift_px.

    Returns:
        M: (3, 3) pixel map of image content, p_new ~ M p_old (M = T K_f Rz K_f^-1 Fl).
        K_new: (3, 3) intrinsics of the warped image (K_new = T K_f).
        Rz: (3, 3) camera-frame rotation (Rz(0) = identity when rotate_deg is 0).
    """
    return augmented_camera(K, aug.rotate_deg, aug.shift_px, aug.flip, size[0])


def render_camera(camera: CameraSpec, aug: AugmentSpec) -> tuple[CameraSpec, tuple[int, int, int, int]]:
    """The camera to render so that the augmented image has colour at every pixel.

    The window is core.geometry.render_window's (the final image's preimage under the
    warp, with the bilinear footprint); its camera is `camera` with the principal point
    moved by (-x0, -y0) and the window's size: the same rays through the same pixel
    centres, a translation of the pixel grid, so nothing else of K changes, and the K
    recorded with the sample (warp_render's K_new) is the one computed from `camera`.

    Args:
        camera: the spec's camera (the unaugmented image). aug: shift_px, rotate_deg, flip.

    Returns:
        (render camera, window): window = (x0, y0, W, H) as warp_render takes it, W x H
        the output size (camera.width, camera.height).
    """
    K = camera.K_array
    x0, y0, width, height = render_window(K, (camera.width, camera.height), aug.rotate_deg, aug.shift_px, aug.flip)
    K_window = K.copy()
    K_window[0, 2] -= x0
    K_window[1, 2] -= y0
    return (
        CameraSpec(width, height, tuple(float(x) for x in K_window.reshape(-1))),
        (x0, y0, camera.width, camera.height),
    )


def _move_array(a: np.ndarray, dx: int, dy: int, shape: tuple[int, int]) -> np.ndarray:
    """out[v, u] = a[v - dy, u - dx] on an (H, W) = `shape` canvas; uncovered pixels are 0. Exact (slicing)."""
    h, w = shape
    out = np.zeros((h, w, *a.shape[2:]), dtype=a.dtype)
    hs, ws = a.shape[:2]
    v0, v1, u0, u1 = max(dy, 0), min(h, hs + dy), max(dx, 0), min(w, ws + dx)
    if v1 > v0 and u1 > u0:
        out[v0:v1, u0:u1] = a[v0 - dy : v1 - dy, u0 - dx : u1 - dx]
    return out


def _remap_nearest(a: np.ndarray, near_x: np.ndarray, near_y: np.ndarray) -> np.ndarray:
    """a at the integer source pixels (near_x, near_y) (float32, integer-valued); 0 outside."""
    if a.dtype in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
        return cv2.remap(a, near_x, near_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    h, w = a.shape[:2]  # dtypes OpenCV's remap does not take (e.g. int32 ids)
    ix, iy = near_x.astype(np.int64), near_y.astype(np.int64)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    out = a[np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)]
    out[~inside] = 0
    return out


def _source_positions(inv: np.ndarray, us: np.ndarray, vs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Source position (map_x, map_y) of the output pixel centres us x vs: p_old = M^-1 p_new
    (M is affine: Rz keeps the optical axis, so the last row of K Rz K^-1 is [0, 0, 1])."""
    u, v = us.astype(np.float64)[None, :], vs.astype(np.float64)[:, None]
    return inv[0, 0] * u + (inv[0, 1] * v + inv[0, 2]), inv[1, 0] * u + (inv[1, 1] * v + inv[1, 2])


def _rasterise_ids_depth(
    meshes: Sequence[WarpMesh],
    camera_map: np.ndarray,
    K_new: np.ndarray,
    inv: np.ndarray,
    shape: tuple[int, int],
    source_shape: tuple[int, int],
    id_dtype: np.dtype,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact ids and z of the posed meshes in the warped camera, on the pixels the render saw.

    Args:
        meshes: WarpMesh per object, poses in the render's camera.
        camera_map: (3, 3) render camera -> warped camera (Rz, or Rz F after a flip).
        K_new: (3, 3) intrinsics of the warped image.
        inv: (3, 3) the inverse of the warp (output pixel -> render pixel); an output
            pixel counts when its nearest render pixel is inside the render.
        shape: (H, W) of the output image.
        source_shape: (H, W) of the render.
        id_dtype: dtype of the id map (the render's).

    Returns:
        ids (H, W) id_dtype, 0 where no object or not seen; depth (H, W) float32 metres, 0 there.

    Raises:
        ValueError: an object crosses the camera plane, or a mesh's arrays are malformed.
    """
    h, w = shape
    hs, ws = source_shape
    mirrored = np.linalg.det(camera_map) < 0
    tris, tri_z, owner = [], [], []
    for k, (instance_id, vertices, faces, closed, R, t) in enumerate(meshes):
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"meshes[{k}] (instance {instance_id}): faces must be (m, 3), got {faces.shape}")
        R2, t2 = rotate_poses(camera_map, R, t)  # without a flip, exactly warp_pose (bit for bit)
        cam = transform_points(vertices, R2, t2)
        if cam[:, 2].min() <= 0:
            raise ValueError(f"meshes[{k}] (instance {instance_id}): the object crosses the camera plane")
        tri = np.take(project_points(cam, K_new), faces, axis=0)  # (m, 3, 2); 9x faster than [faces]
        if closed:  # the silhouette's culling (synthgen.core.silhouette): camera-facing triangles only
            area = signed_areas(tri)
            front = area > 0 if mirrored else area < 0  # a flip turns the winding over
            faces, tri = faces[front], tri[front]
        tris.append(tri)
        tri_z.append(cam[:, 2][faces])
        owner.append(np.full(len(faces), instance_id, dtype=np.int64))
    ids = np.zeros((h, w), dtype=id_dtype)
    depth = np.zeros((h, w), dtype=np.float32)
    if not tris:
        return ids, depth
    tri_z_all, tri_all = np.concatenate(tri_z), np.concatenate(tris)
    # Rasterise only the window the triangles span (clipped to the image): the z-buffer's
    # per-pixel arrays then cost the objects' area, not the image's.
    if not len(tri_all):
        return ids, depth
    # Per coordinate (reducing an (n, 2) array over axis 0 runs 2 elements at a time: 35x slower).
    u0, v0 = (max(int(np.ceil(tri_all[..., c].min())), 0) for c in (0, 1))
    u1, v1 = (min(int(np.floor(tri_all[..., c].max())), limit) for c, limit in ((0, w - 1), (1, h - 1)))
    if u1 < u0 or v1 < v0:
        return ids, depth
    window = (slice(v0, v1 + 1), slice(u0, u1 + 1))
    face, z = nearest_depth(tri_all - [u0, v0], tri_z_all, (v1 - v0 + 1, u1 - u0 + 1))
    # Seen: the nearest render pixel, floor(map + 0.5), lies in the render; on the window only.
    map_x, map_y = _source_positions(inv, np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
    map_x += 0.5
    map_y += 0.5
    seen = (map_x >= 0) & (map_x < ws) & (map_y >= 0) & (map_y < hs)
    hit = (face >= 0) & seen
    ids[window][hit] = np.concatenate(owner)[face[hit]]
    depth[window][hit] = z[hit]  # the perspective-correct z the z-buffer kept
    return ids, depth


def warp_render(
    result: RenderResult,
    K: np.ndarray,
    aug: AugmentSpec,
    mirror_symmetric: bool = False,
    meshes: Sequence[WarpMesh] | None = None,
    window: tuple[int, int, int, int] | None = None,
) -> tuple[RenderResult, np.ndarray, np.ndarray]:
    """Apply the flip, in-plane rotation and shift of `aug` to a render, pose-exactly.

    See the module docstring for the conventions (content turns clockwise on screen for
    rotate_deg > 0; flip, then rotation, then shift). Without rotation nothing is
    resampled: the flip and the integer shift are exact array moves of every array. With
    a rotation, rgb and alpha are resampled bilinearly (premultiplied, so edges stay
    correct); instance ids and depth are rasterised from `meshes` in the warped camera
    (exact: the object seen at each output pixel centre, and its z), or, without
    `meshes`, take the source pixel nearest each output pixel centre (never blended, but
    about one pixel off along every edge; module docstring). Output pixels whose nearest
    source pixel lies outside the render get rgb 0, alpha 0, id 0, depth 0 either way
    (the render saw nothing there); a render of `render_camera`'s window has none.

    Args:
        result: the render (rgb (h, w, 3) float32 premultiplied linear, alpha (h, w),
            instance_ids (h, w) uint16, depth (h, w) float32 metres).
        K: (3, 3) intrinsics of the unaugmented image (the spec's camera).
        aug: shift_px, rotate_deg and flip are used; colour fields are ignored here.
        mirror_symmetric: the caller's word that every object in the image is
            mirror-symmetric; required for aug.flip.
        meshes: every object of the render (WarpMesh: instance_id, vertices, faces,
            closed, R, t in the render's camera); used only for a rotation.
        window: (x0, y0, W, H): the render covers pixels x0..x0+w-1, y0..y0+h-1 of the
            unaugmented image's pixel grid (render_camera), and the output is W x H;
            None: the render is the unaugmented image itself, (0, 0, w, h).

    Returns:
        (warped, K_new, Rz): the warped RenderResult (W x H), the (3, 3) intrinsics of the
        warped image (from K alone: the window never changes it), and the camera-frame
        rotation; update poses with warp_pose (R' = Rz R, t' = Rz t, with the flip first
        when aug.flip).

    Raises:
        ValueError: aug.flip without mirror_symmetric; a non-integer shift; bad shapes; an
            object of `meshes` that crosses the camera plane.
    """
    if aug.flip and not mirror_symmetric:
        raise ValueError("aug.flip on an image whose objects are not all mirror-symmetric (pass mirror_symmetric=True)")
    hs, ws = result.alpha.shape
    if result.rgb.shape != (hs, ws, 3) or result.instance_ids.shape != (hs, ws) or result.depth.shape != (hs, ws):
        raise ValueError(
            f"render arrays disagree: rgb {result.rgb.shape}, alpha {result.alpha.shape}, "
            f"instance_ids {result.instance_ids.shape}, depth {result.depth.shape}"
        )
    x0, y0, w, h = window if window is not None else (0, 0, ws, hs)
    M, K_new, Rz = warp_matrix(K, (w, h), aug)
    # Render pixel -> output pixel: the window's pixel (i, j) is the image's (x0 + i, y0 + j).
    M = M @ np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
    arrays = (result.rgb, result.alpha, result.instance_ids, result.depth)
    if not aug.rotate_deg:
        if aug.flip:  # the mirrored render, whose pixel i is the render's ws - 1 - i
            arrays = tuple(a[:, ::-1] for a in arrays)
            M = M @ np.array([[-1.0, 0.0, ws - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        dx, dy = int(np.rint(M[0, 2])), int(np.rint(M[1, 2]))  # integers: checked by warp_matrix
        rgb, alpha, ids, depth = (np.ascontiguousarray(_move_array(a, dx, dy, (h, w))) for a in arrays)
    else:
        inv = np.linalg.inv(M)
        # Colour and alpha apart (the same sample points, M^-1 p): no stacked copy to make or split.
        rgb, alpha = (
            cv2.warpAffine(
                np.ascontiguousarray(a, dtype=np.float32), M[:2], (w, h), flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT, borderValue=(0.0,) * 4,
            )
            for a in (result.rgb, result.alpha)
        )  # fmt: skip
        alpha = np.clip(alpha, 0.0, 1.0)
        if meshes is None:
            # Nearest source pixel, rounded here (exact integer-valued maps), so OpenCV's own
            # rounding never matters; samples outside the source read the constant 0.
            map_x, map_y = _source_positions(inv, np.arange(w), np.arange(h))
            near_x, near_y = np.floor(map_x + 0.5).astype(np.float32), np.floor(map_y + 0.5).astype(np.float32)
            ids, depth = (_remap_nearest(a, near_x, near_y) for a in (result.instance_ids, result.depth))
        else:
            camera_map = Rz @ MIRROR_F if aug.flip else Rz
            ids, depth = _rasterise_ids_depth(
                meshes, camera_map, K_new, inv, (h, w), (hs, ws), result.instance_ids.dtype
            )
    warped = RenderResult(
        rgb=np.ascontiguousarray(rgb, dtype=np.float32),
        alpha=np.ascontiguousarray(alpha, dtype=np.float32),
        instance_ids=ids,
        depth=depth,
        renderer=result.renderer,
        info=dict(result.info),
    )
    return warped, K_new, Rz


# --------------------------------------------------------------------------- colour


def _luma(srgb: np.ndarray) -> np.ndarray:
    """(H, W) Rec. 709 luma of (H, W, 3) float32 (one OpenCV pass; numpy's matmul is slower)."""
    return cv2.transform(np.ascontiguousarray(srgb, dtype=np.float32), _LUMA[None, :])


def _gaussian_noise(shape: tuple[int, ...], std: float, seed: int) -> np.ndarray:
    """float32 N(0, std^2) of `shape`, reproducible from `seed`.

    OpenCV's generator (seeded per call; its state is per thread), about 3x faster than
    numpy's float32 standard_normal on a 640x480x3 image.
    """
    out = np.empty(shape, dtype=np.float32)
    cv2.setRNGSeed(int(seed) % 2**31)
    cv2.randn(out.reshape(shape[0], -1), 0.0, float(std))  # one channel: a scalar std applies to it all
    return out


def augment_colour(linear_rgb: np.ndarray, aug: AugmentSpec) -> np.ndarray:
    """Photometric augmentation of a composited linear image, ending in the one sRGB encode.

    Steps, each skipped at its identity value:
      1. exposure (linear): x * 2**exposure_stops;
      2. blur (linear, as optics blur light): Gaussian, sigma blur_sigma_px, reflected borders;
      3. encode to sRGB floats (clipped to [0, 1], as a sensor saturates);
      4. contrast (sRGB, as torchvision's): g + c (x - g), g the image's mean luma;
      5. luma blend (sRGB; the field aug.saturation, as torchvision's adjust_saturation):
         y + s (x - y), y the pixel's luma (Rec. 709 weights). This is NOT the HSV
         saturation scale of synthgen.core.colour.adjust_hsv (material jitter): s = 0
         gives the pixel's luma grey, s > 1 pushes colours away from it;
      6. hue (sRGB): adjust_hsv(x, hue_shift=aug.hue), the one HSV jitter (turns);
      7. noise (sRGB): + N(0, noise_std^2) per pixel and channel, drawn from noise_seed;
      8. quantise to uint8 (clip, round).
    With an identity AugmentSpec the output equals linear_to_srgb_u8(linear_rgb) exactly.

    Args:
        linear_rgb: (H, W, 3) float linear light.
        aug: exposure_stops, blur_sigma_px, contrast, saturation (the luma-blend factor),
            hue, noise_std, noise_seed.

    Returns:
        (H, W, 3) uint8 sRGB.
    """
    x = np.asarray(linear_rgb, dtype=np.float32)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3), got {x.shape}")
    if aug.exposure_stops:
        x = x * np.float32(2.0**aug.exposure_stops)
    if aug.blur_sigma_px > 0:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=float(aug.blur_sigma_px), borderType=cv2.BORDER_REFLECT_101)
    s = linear_to_srgb(x)  # a new array: the steps below work in place
    if aug.contrast != 1.0:
        grey = np.float32(cv2.mean(_luma(s))[0])
        s -= grey
        s *= np.float32(aug.contrast)
        s += grey
        np.clip(s, 0.0, 1.0, out=s)
    if aug.saturation != 1.0:  # luma blend y + k (x - y) = (k I + (1 - k) 1 w^T) x: one 3x3 transform
        k = np.float32(aug.saturation)
        blend = k * np.eye(3, dtype=np.float32) + (np.float32(1.0) - k) * _LUMA[None, :]
        s = cv2.transform(s, blend)
        np.clip(s, 0.0, 1.0, out=s)
    if aug.hue % 1.0:
        s = adjust_hsv(s, hue_shift=aug.hue)
    if aug.noise_std > 0:
        s += _gaussian_noise(s.shape, aug.noise_std, aug.noise_seed)
    return quantise(s)
