"""Compositing, pose-exact 2D augmentation and colour augmentation (synthgen.finish.composite)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from synthgen.assets.die import build_die
from synthgen.core.colour import (
    adjust_hsv,
    linear_to_srgb,
    linear_to_srgb_u8,
    quantise,
    spread_channels,
    srgb_to_linear,
)
from synthgen.core.geometry import augmented_camera, project_points, random_rotations
from synthgen.core.silhouette import silhouette
from synthgen.finish.composite import (
    MIRROR_XZ,
    augment_colour,
    composite,
    flip_pose,
    warp_pose,
    warp_render,
)
from synthgen.scene.spec import AugmentSpec, RenderResult

W, H = 320, 240
K_SQUARE = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
K_ANISO = np.array([[520.0, 0.0, 142.3], [0.0, 410.0, 131.7], [0.0, 0.0, 1.0]])  # fx != fy, off-centre


@pytest.fixture(scope="module")
def die_mesh():
    v, f = build_die().welded()
    return v * 2.0, f  # a 32 mm cube: ~100 px across at z = 0.15 m


@pytest.fixture(scope="module")
def offset_box():
    """A box symmetric under y -> -y (the model's x-z plane) but not under x -> -x."""
    box = trimesh.creation.box(extents=(0.03, 0.02, 0.015))
    return np.asarray(box.vertices) + [0.012, 0.0, 0.0], np.asarray(box.faces)


def mask_of(mesh, R, t, K):
    v, f = mesh
    return silhouette(v, f, R, t, K, (W, H), closed=True).image_mask()


def render_from_mask(mask: np.ndarray, depth_value: float = 0.15) -> RenderResult:
    """A fake render of one object: ids 1, alpha 1, a colour and a varying depth on the mask."""
    rng = np.random.default_rng(0)
    depth = np.where(mask, depth_value + rng.uniform(0, 0.01, mask.shape), 0.0).astype(np.float32)
    rgb = np.where(mask[..., None], np.float32([0.6, 0.3, 0.1]), 0.0).astype(np.float32)
    return RenderResult(rgb, mask.astype(np.float32), mask.astype(np.uint16), depth, "test")


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def backproject(u: float, v: float, z: float, K: np.ndarray) -> np.ndarray:
    return z * np.linalg.solve(K, [u, v, 1.0])


# --------------------------------------------------------------------------- compositing


def test_half_alpha_pixel_is_the_average_of_object_and_background_in_linear_light():
    colour = np.float32([0.8, 0.2, 0.05])
    rgb = np.broadcast_to(0.5 * colour, (2, 2, 3)).astype(np.float32)  # premultiplied
    alpha = np.full((2, 2), 0.5, np.float32)
    bg = np.full((2, 2, 3), [200, 100, 30], np.uint8)
    out = composite(rgb, alpha, bg)
    np.testing.assert_allclose(out, 0.5 * colour + 0.5 * srgb_to_linear(bg), atol=1e-7)


def test_zero_alpha_gives_back_the_background_and_full_alpha_the_object():
    bg = np.random.default_rng(1).integers(0, 256, (4, 5, 3), dtype=np.uint8)
    zero = composite(np.zeros((4, 5, 3), np.float32), np.zeros((4, 5), np.float32), bg)
    assert np.array_equal(linear_to_srgb_u8(zero), bg)
    obj = np.full((4, 5, 3), 0.25, np.float32)
    np.testing.assert_array_equal(composite(obj, np.ones((4, 5), np.float32), bg), obj)


def test_srgb_round_trip_is_exact_for_every_8_bit_value():
    values = np.arange(256, dtype=np.uint8)
    assert np.array_equal(linear_to_srgb_u8(srgb_to_linear(values)), values)
    np.testing.assert_allclose(srgb_to_linear(values), srgb_to_linear(values / 255.0), atol=1e-6)


# --------------------------------------------------------------------------- shift


def test_shift_moves_content_and_principal_point_by_exactly_dx_dy(die_mesh):
    R, t = random_rotations(np.random.default_rng(2)), np.array([0.0, 0.0, 0.15])
    mask = mask_of(die_mesh, R, t, K_SQUARE)
    result = render_from_mask(mask)
    u, v = 150, 110  # a marker pixel with an exact 3D point behind it
    result.instance_ids[v, u] = 7
    X = backproject(u, v, 0.15, K_SQUARE)
    dx, dy = 9, -6
    warped, K_new, Rz = warp_render(result, K_SQUARE, AugmentSpec(shift_px=(dx, dy)))

    assert np.array_equal(Rz, np.eye(3))
    assert (K_new[0, 2], K_new[1, 2]) == (K_SQUARE[0, 2] + dx, K_SQUARE[1, 2] + dy)
    np.testing.assert_allclose(project_points(X[None], K_new)[0], [u + dx, v + dy], atol=1e-9)
    assert warped.instance_ids[v + dy, u + dx] == 7
    assert np.array_equal(warped.instance_ids[: H + dy, dx:], result.instance_ids[-dy:, : W - dx])
    assert np.array_equal(warped.depth[: H + dy, dx:], result.depth[-dy:, : W - dx])
    assert not warped.instance_ids[:, :dx].any() and not warped.alpha[H + dy :].any()
    assert iou(warped.instance_ids > 0, mask_of(die_mesh, R, t, K_new)) > 0.999


def test_non_integer_shift_is_refused():
    result = render_from_mask(np.zeros((H, W), bool))
    with pytest.raises(ValueError, match="integers"):
        warp_render(result, K_SQUARE, AugmentSpec(shift_px=(1.5, 0)))


# --------------------------------------------------------------------------- rotation


def test_positive_rotation_turns_content_from_plus_u_towards_plus_v():
    """Rz(+90 deg), fx = fy: a point right of the principal point moves below it (clockwise on screen)."""
    cx, cy = int(K_SQUARE[0, 2]), int(K_SQUARE[1, 2])
    blob = np.zeros((H, W), bool)
    blob[cy - 2 : cy + 3, cx + 40 - 2 : cx + 40 + 3] = True
    warped, K_new, Rz = warp_render(render_from_mask(blob), K_SQUARE, AugmentSpec(rotate_deg=90.0))
    vs, us = np.nonzero(warped.instance_ids)
    assert (us.mean(), vs.mean()) == pytest.approx((cx, cy + 40), abs=1e-9)
    X = backproject(cx + 40, cy, 0.2, K_SQUARE)
    np.testing.assert_allclose(project_points((Rz @ X)[None], K_new)[0], [cx, cy + 40], atol=1e-9)
    np.testing.assert_allclose(Rz, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


@pytest.mark.parametrize("angle", [33.0, -71.0])
def test_rotated_blob_lands_where_the_rotated_3d_point_projects(angle):
    u, v, z = 190.0, 90.0, 0.3
    blob = np.hypot(*np.meshgrid(np.arange(W) - u, np.arange(H) - v)) <= 4
    warped, K_new, Rz = warp_render(render_from_mask(blob), K_ANISO, AugmentSpec(rotate_deg=angle))
    vs, us = np.nonzero(warped.instance_ids)
    target = project_points((Rz @ backproject(u, v, z, K_ANISO))[None], K_new)[0]
    assert np.hypot(us.mean() - target[0], vs.mean() - target[1]) < 0.3


@pytest.mark.parametrize("K", [K_SQUARE, K_ANISO], ids=["fx=fy", "fx!=fy,off-centre"])
@pytest.mark.parametrize("angle", [8.0, 30.0, -120.0])
def test_rotated_id_mask_matches_object_rasterised_with_rotated_pose(die_mesh, K, angle):
    R, t = random_rotations(np.random.default_rng(3)), np.array([0.008, -0.006, 0.18])
    warped, K_new, Rz = warp_render(render_from_mask(mask_of(die_mesh, R, t, K)), K, AugmentSpec(rotate_deg=angle))
    R2, t2 = warp_pose(R, t, Rz)
    np.testing.assert_allclose(R2, Rz @ R)
    np.testing.assert_allclose(t2, Rz @ t)
    assert np.array_equal(K_new, K)  # a rotation about the optical axis keeps the intrinsics
    assert iou(warped.instance_ids > 0, mask_of(die_mesh, R2, t2, K_new)) >= 0.97
    # The opposite sign puts the object somewhere else: the test would catch a sign slip.
    R3, t3 = warp_pose(R, t, Rz.T)
    assert iou(warped.instance_ids > 0, mask_of(die_mesh, R3, t3, K_new)) < 0.9


def test_pixels_from_outside_the_source_get_alpha_id_and_depth_zero():
    full = np.ones((H, W), bool)
    warped, _, _ = warp_render(render_from_mask(full), K_SQUARE, AugmentSpec(rotate_deg=30.0))
    for corner in [(0, 0), (0, W - 1), (H - 1, 0), (H - 1, W - 1)]:
        assert warped.alpha[corner] == 0 and warped.instance_ids[corner] == 0 and warped.depth[corner] == 0
        assert not warped.rgb[corner].any()
    assert warped.alpha[H // 2, W // 2] == pytest.approx(1.0) and warped.instance_ids[H // 2, W // 2] == 1


def test_rotation_never_blends_ids_and_keeps_depth_values():
    rng = np.random.default_rng(4)
    ids = np.zeros((H, W), np.uint16)
    ids[40:200, 60:160], ids[40:200, 160:260] = 1, 2
    depth = np.where(ids > 0, rng.uniform(0.2, 0.9, (H, W)), 0).astype(np.float32)
    result = RenderResult(np.zeros((H, W, 3), np.float32), (ids > 0).astype(np.float32), ids, depth, "test")
    warped, _, _ = warp_render(result, K_ANISO, AugmentSpec(rotate_deg=17.0, shift_px=(3, -2)))
    assert set(np.unique(warped.instance_ids)) == {0, 1, 2}
    assert np.isin(warped.depth, depth).all()
    assert warped.instance_ids.dtype == np.uint16 and warped.depth.dtype == np.float32
    alpha_edge = warped.alpha[(warped.alpha > 0) & (warped.alpha < 1)]
    assert alpha_edge.size > 0  # rgb/alpha are interpolated (anti-aliased edges), ids are not


# --------------------------------------------------------------------------- flip


def test_flip_mirrors_the_image_and_the_principal_point_exactly(offset_box):
    R, t = random_rotations(np.random.default_rng(5)), np.array([0.01, 0.004, 0.2])
    result = render_from_mask(mask_of(offset_box, R, t, K_ANISO))
    warped, K_new, Rz = warp_render(result, K_ANISO, AugmentSpec(flip=True), mirror_symmetric=True)
    assert np.array_equal(warped.instance_ids, result.instance_ids[:, ::-1])
    assert np.array_equal(warped.depth, result.depth[:, ::-1])
    assert K_new[0, 2] == W - 1 - K_ANISO[0, 2] and K_new[1, 2] == K_ANISO[1, 2]
    assert (K_new[0, 0], K_new[1, 1]) == (K_ANISO[0, 0], K_ANISO[1, 1])
    R2, t2 = warp_pose(R, t, Rz, flip=True, S=MIRROR_XZ)
    assert np.linalg.det(R2) == pytest.approx(1.0)
    assert iou(warped.instance_ids > 0, mask_of(offset_box, R2, t2, K_new)) >= 0.97
    # Without the model-side reflection S the pose is not a rotation; with the wrong plane it is wrong.
    R3, t3 = flip_pose(R, t, np.diag([-1.0, 1.0, 1.0]))
    assert iou(warped.instance_ids > 0, mask_of(offset_box, R3, t3, K_new)) < 0.9


def test_flip_rotation_and_shift_together_stay_pose_exact(offset_box):
    R, t = random_rotations(np.random.default_rng(6)), np.array([-0.006, 0.005, 0.2])
    aug = AugmentSpec(flip=True, rotate_deg=-25.0, shift_px=(-7, 5))
    result = render_from_mask(mask_of(offset_box, R, t, K_ANISO))
    warped, K_new, Rz = warp_render(result, K_ANISO, aug, mirror_symmetric=True)
    R2, t2 = warp_pose(R, t, Rz, flip=True, S=MIRROR_XZ)
    assert iou(warped.instance_ids > 0, mask_of(offset_box, R2, t2, K_new)) >= 0.97


def test_flip_is_refused_unless_the_caller_says_the_objects_are_mirror_symmetric():
    result = render_from_mask(np.zeros((H, W), bool))
    with pytest.raises(ValueError, match="mirror-symmetric"):
        warp_render(result, K_SQUARE, AugmentSpec(flip=True))
    with pytest.raises(ValueError, match="mirror-symmetry plane"):
        warp_pose(np.eye(3), np.array([0.0, 0.0, 0.2]), np.eye(3), flip=True)


# --------------------------------------------------------------------------- identity


def test_identity_augmentation_changes_nothing():
    rng = np.random.default_rng(7)
    alpha = rng.uniform(0, 1, (H, W)).astype(np.float32)
    result = RenderResult(
        (rng.uniform(0, 1, (H, W, 3)) * alpha[..., None]).astype(np.float32),
        alpha,
        rng.integers(0, 4, (H, W)).astype(np.uint16),
        rng.uniform(0, 2, (H, W)).astype(np.float32),
        "test",
        {"samples": 8},
    )
    warped, K_new, Rz = warp_render(result, K_ANISO, AugmentSpec())
    for name in ("rgb", "alpha", "instance_ids", "depth"):
        a, b = getattr(warped, name), getattr(result, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert np.array_equal(K_new, K_ANISO) and np.array_equal(Rz, np.eye(3))
    assert warped.info == result.info and warped.renderer == "test"
    linear = rng.uniform(0, 1.2, (H, W, 3)).astype(np.float32)
    assert np.array_equal(augment_colour(linear, AugmentSpec()), linear_to_srgb_u8(linear))


def test_rotation_by_a_full_turn_keeps_the_image_near_exact():
    rng = np.random.default_rng(8)
    mask = np.zeros((H, W), bool)
    mask[60:180, 80:240] = True
    result = render_from_mask(mask)
    result.rgb[mask] = rng.uniform(0, 1, (mask.sum(), 3)).astype(np.float32)
    warped, _, Rz = warp_render(result, K_ANISO, AugmentSpec(rotate_deg=360.0))
    np.testing.assert_allclose(Rz, np.eye(3), atol=1e-12)
    assert np.array_equal(warped.instance_ids, result.instance_ids)
    np.testing.assert_allclose(warped.rgb, result.rgb, atol=1e-3)


# --------------------------------------------------------------------------- colour


def linear_image(seed: int = 9) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 0.45, (48, 64, 3)).astype(np.float32)


def test_exposure_of_one_stop_doubles_linear_values():
    linear = linear_image()
    out = augment_colour(linear, AugmentSpec(exposure_stops=1.0))
    assert np.array_equal(out, linear_to_srgb_u8(2.0 * linear))
    darker = augment_colour(linear, AugmentSpec(exposure_stops=-2.0))
    assert np.array_equal(darker, linear_to_srgb_u8(linear / 4.0))


def test_seeded_noise_is_reproducible_and_has_the_requested_std():
    linear = np.full((200, 200, 3), 0.2, np.float32)
    aug = AugmentSpec(noise_std=0.02, noise_seed=11)
    a, b = augment_colour(linear, aug), augment_colour(linear, aug)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, augment_colour(linear, dataclasses.replace(aug, noise_seed=12)))
    clean = augment_colour(linear, AugmentSpec()).astype(np.float64)
    assert np.std(a - clean) / 255.0 == pytest.approx(0.02, rel=0.05)


def test_zero_saturation_gives_grey_and_zero_contrast_a_flat_image():
    linear = linear_image()
    grey = augment_colour(linear, AugmentSpec(saturation=0.0)).astype(int)
    assert np.abs(grey[..., 0] - grey[..., 1]).max() <= 1 and np.abs(grey[..., 1] - grey[..., 2]).max() <= 1
    flat = augment_colour(linear, AugmentSpec(contrast=0.0))
    assert flat.max() - flat.min() <= 1
    more = augment_colour(linear, AugmentSpec(contrast=1.5)).astype(float)
    assert more.std() > augment_colour(linear, AugmentSpec()).astype(float).std()


def test_luma_blend_is_y_plus_s_times_x_minus_y_per_pixel():
    """The one-transform luma blend computes clip(y + s (x - y)), y the pixel's Rec. 709 luma."""
    linear = linear_image(4)
    s = linear_to_srgb(linear).astype(np.float64)
    y = s @ np.array([0.2126, 0.7152, 0.0722])
    for k in (0.0, 0.6, 1.7):
        expected = np.clip(y[..., None] + k * (s - y[..., None]), 0.0, 1.0)
        got = augment_colour(linear, AugmentSpec(saturation=k)).astype(float)
        assert np.abs(got - np.rint(expected * 255)).max() <= 1
        assert np.mean(got == np.rint(expected * 255)) > 0.99


def test_quantise_of_float32_is_the_numpy_rounding_bit_for_bit():
    """quantise's OpenCV route gives np.clip(np.rint(x * 255)) exactly: ties, their float32
    neighbours, values outside [0, 1] and non-finite values included."""
    rng = np.random.default_rng(5)
    halves = np.arange(511, dtype=np.float32) / np.float32(510)  # k / 510: the ties, x * 255 = k / 2
    x = np.concatenate([
        rng.uniform(-0.2, 1.2, 5000).astype(np.float32), halves,
        np.nextafter(halves, np.float32(2)), np.nextafter(halves, np.float32(-1)),
        np.float32([np.inf, -np.inf, 0.0, 1.0, -0.0]),
    ])  # fmt: skip
    with np.errstate(invalid="ignore"):
        expected = np.clip(np.rint(x * np.float32(255.0)), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(quantise(x), expected)
    np.testing.assert_array_equal(quantise(x[:4800].reshape(40, 40, 3)), expected[:4800].reshape(40, 40, 3))
    assert quantise(np.float64(0.5)) == 128 and quantise(np.zeros((0, 3), np.float32)).shape == (0, 3)


def test_spread_channels_multiplies_like_broadcasting_bit_for_bit():
    rng = np.random.default_rng(6)
    image, w = rng.random((31, 17, 3), dtype=np.float32), rng.random((31, 17), dtype=np.float32)
    out = image.copy()
    out *= spread_channels(w)
    np.testing.assert_array_equal(out, image * w[..., None])
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        spread_channels(image)


def test_hue_shift_of_a_third_turn_maps_red_to_green():
    red = np.zeros((4, 4, 3), np.float32)
    red[..., 0] = 0.5
    out = augment_colour(red, AugmentSpec(hue=1 / 3)).astype(int)
    expected = linear_to_srgb_u8(np.float32([0.0, 0.5, 0.0])).astype(int)
    assert np.abs(out - expected).max() <= 1


@pytest.mark.parametrize("turns", [0.02, 0.5, 0.999, -0.02, 7.25])
def test_hue_shift_wraps_exactly_as_the_float32_remainder(turns):
    """adjust_hsv's in-place wrap (one subtraction of 360) is bit for bit OpenCV's HSV with
    (h + 360 * shift) % 360, hues next to 360 degrees included."""
    import cv2

    rng = np.random.default_rng(3)
    rgb = rng.random((64, 64, 3), dtype=np.float32)
    rgb[0, :3] = [[1.0, 0.0, 1e-4], [1.0, 1e-6, 0.5], [0.2, 0.0, 0.2 - 1e-7]]  # hues just under 360
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0] + np.float32(360.0 * (turns % 1.0))) % np.float32(360.0)
    expected = np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0.0, 1.0)
    np.testing.assert_array_equal(adjust_hsv(rgb, hue_shift=turns), expected)


def test_hue_augmentation_is_the_one_hsv_jitter_and_leaves_luma_blend_apart():
    linear = linear_image(10)
    s = linear_to_srgb(linear)
    assert np.array_equal(augment_colour(linear, AugmentSpec(hue=0.13)), quantise(adjust_hsv(s, hue_shift=0.13)))
    # The luma blend (aug.saturation) is not adjust_hsv's saturation scale: 0 gives each pixel's luma grey.
    grey = augment_colour(linear, AugmentSpec(saturation=0.0)).astype(float)
    luma = quantise(s @ np.float32([0.2126, 0.7152, 0.0722])).astype(float)
    assert np.abs(grey - luma[..., None]).max() <= 1
    hsv_grey = quantise(adjust_hsv(s, saturation_scale=0.0)).astype(float)  # the max channel, not the luma
    assert np.abs(hsv_grey - quantise(s.max(axis=-1))[..., None]).max() <= 1
    assert np.abs(hsv_grey - grey).max() > 20


def test_blur_smooths_noise_and_keeps_the_mean():
    linear = linear_image()
    blurred = augment_colour(linear, AugmentSpec(blur_sigma_px=2.0)).astype(float)
    sharp = augment_colour(linear, AugmentSpec()).astype(float)
    assert blurred.std() < 0.5 * sharp.std()
    assert srgb_to_linear(blurred / 255).mean() == pytest.approx(linear.mean(), rel=0.03)


@pytest.mark.parametrize("angle", [40.0, -65.0, 150.0])
def test_a_point_right_of_the_principal_point_moves_by_r_cos_a_r_sin_a(angle):
    """fx = fy: the image warp takes a disc at (cx + r, cy) to (cx + r cos a, cy + r sin a),
    and the warped pose projects there too."""
    cx, cy, r = K_SQUARE[0, 2], K_SQUARE[1, 2], 60.0
    disc = np.hypot(*np.meshgrid(np.arange(W) - (cx + r), np.arange(H) - cy)) <= 5
    warped, K_new, Rz = warp_render(render_from_mask(disc), K_SQUARE, AugmentSpec(rotate_deg=angle))
    a = np.deg2rad(angle)
    expected = (cx + r * np.cos(a), cy + r * np.sin(a))
    vs, us = np.mgrid[:H, :W]
    weight = warped.alpha.sum()
    centroid = ((us * warped.alpha).sum() / weight, (vs * warped.alpha).sum() / weight)
    assert centroid == pytest.approx(expected, abs=0.02)
    _, t_new = warp_pose(np.eye(3), backproject(cx + r, cy, 0.25, K_SQUARE), Rz)
    np.testing.assert_allclose(project_points(t_new, K_new), expected, atol=1e-9)
    assert t_new[2] == pytest.approx(0.25)  # depth is unchanged


def test_int32_ids_are_warped_like_uint16_ids():
    ids = np.zeros((H, W), np.uint16)
    ids[50:150, 70:200] = 3
    ids[80:120, 100:150] = 70
    result = RenderResult(np.zeros((H, W, 3), np.float32), (ids > 0).astype(np.float32), ids, ids / 100.0, "test")
    result.depth = result.depth.astype(np.float32)
    aug = AugmentSpec(rotate_deg=-41.0, shift_px=(4, 2))
    a, _, _ = warp_render(result, K_ANISO, aug)
    b, _, _ = warp_render(dataclasses.replace(result, instance_ids=ids.astype(np.int32)), K_ANISO, aug)
    assert b.instance_ids.dtype == np.int32 and np.array_equal(a.instance_ids, b.instance_ids)


# --------------------------------------------------------------------------- render window


def window_render(camera, scene_colour) -> RenderResult:
    """A fake render through `camera` whose colour is a smooth function of the ray (the
    normalised image point), so renders of one scene through different cameras agree."""
    Ki = np.linalg.inv(camera.K_array)
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    x, y = Ki[0, 0] * u + Ki[0, 2], Ki[1, 1] * v + Ki[1, 2]
    rgb = np.stack([scene_colour(x, y), scene_colour(y, x), np.full_like(x, 0.5)], axis=-1).astype(np.float32)
    alpha = np.ones(x.shape, np.float32)  # covered everywhere: rgb is premultiplied by 1
    return RenderResult(rgb, alpha, np.ones(x.shape, np.uint16), np.full(x.shape, 0.3, np.float32), "test")


def random_augmentations(count: int, seed: int, flip: bool = False):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        fx = rng.uniform(150.0, 900.0)
        K = np.array([[fx, 0.0, rng.uniform(0, W)], [0.0, fx * rng.uniform(0.8, 1.25), rng.uniform(0, H)], [0, 0, 1]])
        shift = tuple(int(s) for s in rng.integers(-40, 41, 2))
        angle = float(rng.uniform(-40.0, 40.0)) if rng.uniform() < 0.8 else 0.0
        yield K, AugmentSpec(shift_px=shift, rotate_deg=angle, flip=flip)


@pytest.mark.parametrize("flip", [False, True], ids=["", "flipped"])
def test_render_window_covers_the_augmented_images_preimage_with_the_bilinear_footprint(flip):
    """A render that covers its whole window (alpha 1 everywhere) warps to an image with
    alpha 1 at every pixel: every sample the warp reads lies inside the window."""
    from synthgen.finish.composite import render_camera
    from synthgen.scene.spec import CameraSpec

    for K, aug in random_augmentations(60, seed=25, flip=flip):
        camera = CameraSpec(W, H, tuple(K.reshape(-1)))
        render_cam, window = render_camera(camera, aug)
        result = window_render(render_cam, lambda x, y: 0.5 + 0.2 * np.sin(9 * x) * np.cos(7 * y))
        warped, _, _ = warp_render(result, K, aug, mirror_symmetric=flip, window=window)
        assert warped.alpha.shape == (H, W)
        assert warped.alpha.min() >= 1.0 - 1e-6, (aug, window)
        assert (warped.instance_ids == 1).all() and (warped.depth == np.float32(0.3)).all()


@pytest.mark.parametrize("flip", [False, True], ids=["", "flipped"])
def test_render_window_keeps_k_new_and_the_warped_colour_of_the_unwidened_render(flip):
    """K_new is the one computed from the spec's K alone, bit for bit; where the old render
    (the image's own frame) covered a pixel, the window render gives it the same colour."""
    from synthgen.finish.composite import render_camera
    from synthgen.scene.spec import CameraSpec

    def colour(x, y):
        return 0.5 + 0.2 * np.sin(9 * x) * np.cos(7 * y)

    for K, aug in random_augmentations(30, seed=26, flip=flip):
        camera = CameraSpec(W, H, tuple(K.reshape(-1)))
        render_cam, window = render_camera(camera, aug)
        new, K_new, Rz = warp_render(window_render(render_cam, colour), K, aug, mirror_symmetric=flip, window=window)
        old, K_old, Rz_old = warp_render(window_render(camera, colour), K, aug, mirror_symmetric=flip)
        _, K_expected, _ = augmented_camera(K, aug.rotate_deg, aug.shift_px, flip, W)
        assert np.array_equal(K_new, K_old) and np.array_equal(K_new, K_expected) and np.array_equal(Rz, Rz_old)
        # The window camera is a translation of the pixel grid: only cx, cy move, by integers.
        Kr = render_cam.K_array
        assert (Kr[0, 0], Kr[1, 1], Kr[0, 1]) == (K[0, 0], K[1, 1], 0.0)
        assert Kr[0, 2] - K[0, 2] == pytest.approx(-window[0], abs=1e-9)
        assert Kr[1, 2] - K[1, 2] == pytest.approx(-window[1], abs=1e-9)
        inside = old.alpha >= 1.0 - 1e-6
        assert inside.mean() > 0.3
        np.testing.assert_allclose(new.rgb[inside], old.rgb[inside], atol=2e-3)


def test_an_integer_shift_renders_an_image_sized_window_and_warps_by_copying():
    from synthgen.finish.composite import render_camera
    from synthgen.scene.spec import CameraSpec

    camera = CameraSpec(W, H, tuple(K_ANISO.reshape(-1)))
    aug = AugmentSpec(shift_px=(23, -17))
    render_cam, window = render_camera(camera, aug)
    assert (render_cam.width, render_cam.height) == (W, H) and window == (-23, 17, W, H)
    result = window_render(render_cam, lambda x, y: np.cos(5 * x + 3 * y))
    warped, K_new, _ = warp_render(result, K_ANISO, aug, window=window)
    assert np.array_equal(warped.rgb, result.rgb) and np.array_equal(warped.alpha, result.alpha)
    assert np.array_equal(K_new, render_cam.K_array)  # the render camera is the final camera
