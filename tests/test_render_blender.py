"""BlenderRenderer against our own exact rasteriser: masks, depth, ids, pools, memory, errors.

Every render is real and tiny (160x120, 4 samples). The scenes are built here from the
built-in die (UV texture) and zebra (vertex colours). On a failed mask comparison the
rendered and rasterised masks are written into the test's tmp_path.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from synthgen.core.geometry import project_points, transform_points
from synthgen.core.raster import zbuffer
from synthgen.core.silhouette import silhouette
from synthgen.render.base import RenderError
from synthgen.scene.spec import CameraSpec, LightSpec, MaterialSpec, ObjectSpec, RenderSettings, SceneSpec

W, H = 160, 120
K = (200.0, 0.0, 79.5, 0.0, 200.0, 59.5, 0.0, 0.0, 1.0)


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()


def _object(registry, name: str, instance_id: int, R: np.ndarray, t, material: MaterialSpec | None = None):
    info = registry.get(name)
    return ObjectSpec(
        instance_id=instance_id,
        class_name=name,
        class_id=info.class_id,
        mesh_folder=str(registry.mesh_folder(info)),
        R=tuple(np.asarray(R, dtype=float).ravel()),
        t=tuple(float(x) for x in t),
        material=material or MaterialSpec(),
    )


def _spec(objects, K=K, size=(W, H), samples=4, denoise=False, lights=None, seed=0) -> SceneSpec:
    if lights is None:
        lights = (LightSpec(position=(0.2, -0.3, 0.0), power_w=8.0),)
    return SceneSpec(
        camera=CameraSpec(size[0], size[1], tuple(K)),
        objects=tuple(objects),
        lights=tuple(lights),
        ambient=0.3,
        render=RenderSettings(samples=samples, denoise=denoise),
        seed_path=(0, 0, seed),
    )


def _three_objects(registry):
    """Two dice and a zebra, apart from each other (no occlusion)."""
    return [
        _object(registry, "die", 1, _rotation(30, 40, 10), (0.025, -0.01, 0.12)),
        _object(registry, "die", 2, _rotation(-20, 15, 70), (-0.03, -0.012, 0.13)),
        _object(registry, "zebra_parent", 3, _rotation(10, 35, 0), (0.0, 0.07, 0.4)),
    ]


def _reference_mask(registry, obj: ObjectSpec, K, size) -> np.ndarray:
    v, f = registry.mesh(obj.class_name).welded()
    return silhouette(v, f, obj.R_array, obj.t_array, np.asarray(K).reshape(3, 3), size, closed=True).image_mask()


def _reference_depth(registry, obj: ObjectSpec, K, size) -> np.ndarray:
    """z of the mesh at each pixel centre (perspective-correct), 0 off the mesh."""
    v, f = registry.mesh(obj.class_name).welded()
    cam = transform_points(v, obj.R_array, obj.t_array)
    uv = project_points(cam, np.asarray(K).reshape(3, 3))
    face, bary = zbuffer(uv[f], cam[f][..., 2], (size[1], size[0]))
    depth = np.zeros(face.shape)
    hit = face >= 0
    depth[hit] = 1.0 / np.einsum("kj,kj->k", bary[hit], 1.0 / cam[f][face[hit]][..., 2])
    return depth


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _assert_masks_match(result, registry, spec, tmp_path: Path, min_iou=0.97, min_pixels=300) -> None:
    size = (spec.camera.width, spec.camera.height)
    for obj in spec.objects:
        rendered = result.instance_ids == obj.instance_id
        reference = _reference_mask(registry, obj, spec.camera.K, size)
        if reference.sum() < min_pixels:
            continue
        iou = _iou(rendered, reference)
        if iou < min_iou:
            from PIL import Image

            stem = tmp_path / f"instance{obj.instance_id}"
            Image.fromarray(rendered.astype(np.uint8) * 255).save(f"{stem}_rendered.png")
            Image.fromarray(reference.astype(np.uint8) * 255).save(f"{stem}_reference.png")
            Image.fromarray((rendered ^ reference).astype(np.uint8) * 255).save(f"{stem}_difference.png")
        assert iou >= min_iou, f"instance {obj.instance_id}: IoU {iou:.4f} < {min_iou} (images in {tmp_path})"


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


@pytest.fixture(scope="module")
def renderer():
    from synthgen.render.blender import BlenderRenderer

    r = BlenderRenderer()
    yield r
    r.close()


# ---------------------------------------------------------------- pure helpers (no bpy)


def test_camera_parameters_reject_a_skewed_K():
    from synthgen.render.blender import blender_camera_parameters

    with pytest.raises(ValueError, match=r"camera\.K: .*not a zero-skew pinhole matrix"):
        blender_camera_parameters(CameraSpec(W, H, (200.0, 1.0, 79.5, 0.0, 200.0, 59.5, 0.0, 0.0, 1.0)))


def test_opencv_frame_maps_forward_to_blender_minus_z():
    from synthgen.render.blender import cv_to_blender_world

    T = np.eye(4)
    T[:3, 3] = (0.1, 0.2, 1.0)  # right, down, forward
    np.testing.assert_allclose(cv_to_blender_world(T)[:3, 3], (0.1, -0.2, -1.0))


# ---------------------------------------------------------------- renders


@pytest.mark.slow
def test_instance_masks_match_the_rasteriser(renderer, registry, tmp_path):
    spec = _spec(_three_objects(registry))
    result = renderer.render(spec)
    assert result.instance_ids.shape == (H, W) and result.instance_ids.dtype == np.uint16
    _assert_masks_match(result, registry, spec, tmp_path)


@pytest.mark.slow
def test_depth_is_the_mesh_z_along_the_optical_axis(renderer, registry):
    spec = _spec(_three_objects(registry))
    result = renderer.render(spec)
    assert result.depth.dtype == np.float32
    for obj in spec.objects:
        reference = _reference_depth(registry, obj, spec.camera.K, (W, H))
        both = (result.instance_ids == obj.instance_id) & (reference > 0)
        assert both.sum() > 100
        error = np.abs(result.depth[both] - reference[both])
        assert np.median(error) < 1e-3, f"instance {obj.instance_id}: median depth error {np.median(error):.2e} m"
    assert np.all(result.depth[result.instance_ids == 0] == 0)


@pytest.mark.slow
def test_ids_are_exact_alpha_is_coverage_and_rgb_is_premultiplied(renderer, registry):
    from scipy.ndimage import binary_erosion

    spec = _spec(_three_objects(registry))
    result = renderer.render(spec)
    assert set(np.unique(result.instance_ids).tolist()) <= {0, 1, 2, 3}
    assert result.alpha.dtype == np.float32 and result.rgb.dtype == np.float32
    assert result.alpha.min() >= 0.0 and result.alpha.max() <= 1.0
    inside = binary_erosion(result.instance_ids > 0, iterations=2)
    assert inside.sum() > 500
    assert np.allclose(result.alpha[inside], 1.0, atol=1e-4)
    assert result.rgb[inside].mean() > 0.02  # lit, not black
    outside = binary_erosion(result.instance_ids == 0, iterations=2, border_value=1)
    assert np.abs(result.rgb[outside]).max() < 1e-6 and result.alpha[outside].max() < 1e-6
    assert np.all(result.rgb[result.alpha == 0] == 0)  # premultiplied: no colour without coverage
    assert result.info["renderer"] == "blender" and result.info["samples"] == 4
    assert 0 < result.info["render_seconds"] <= result.info["total_seconds"]


def _linear(srgb: np.ndarray) -> np.ndarray:
    c = srgb / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _reference_albedo(registry, obj: ObjectSpec, pixels: np.ndarray) -> np.ndarray:
    """(k, 3) linear albedo at the pixel centres `pixels` (bool mask): texture at the
    perspective-correct UV, or the interpolated vertex colour."""
    from synthgen.assets.mesh import sample_texture

    mesh = registry.mesh(obj.class_name)
    cam = transform_points(mesh.vertices, obj.R_array, obj.t_array)
    uv = project_points(cam, np.asarray(K).reshape(3, 3))
    face, bary = zbuffer(uv[mesh.faces], cam[mesh.faces][..., 2], (H, W))
    corners = mesh.faces[face[pixels]]
    weights = bary[pixels] / cam[corners][..., 2]
    weights /= weights.sum(axis=1, keepdims=True)
    if mesh.uv is not None:
        tex_uv = np.einsum("kj,kjc->kc", weights, mesh.uv[corners])
        return _linear(sample_texture(mesh.texture, tex_uv).astype(np.float64))
    return np.einsum("kj,kjc->kc", weights, _linear(mesh.vertex_colors[corners].astype(np.float64)))


@pytest.mark.slow
def test_texture_and_vertex_colours_reach_the_image_in_linear_light(renderer, registry):
    from scipy.ndimage import binary_erosion

    # Uniform ambient light only, purely diffuse: a convex object's radiance is albedo x ambient.
    matte = MaterialSpec(roughness=1.0, specular=0.0)
    objects = [dataclasses.replace(o, material=matte) for o in _three_objects(registry)]
    spec = dataclasses.replace(_spec(objects, samples=16, lights=()), ambient=0.5)
    result = renderer.render(spec)
    luminance = np.array([0.2126, 0.7152, 0.0722])
    for obj in objects:
        pixels = binary_erosion(result.instance_ids == obj.instance_id, iterations=1)
        pixels &= _reference_depth(registry, obj, K, (W, H)) > 0
        expected = 0.5 * _reference_albedo(registry, obj, pixels)
        got = result.rgb[pixels]
        ratio = np.median(got.sum(axis=1) / expected.sum(axis=1))
        correlation = np.corrcoef(got @ luminance, expected @ luminance)[0, 1]
        assert 0.85 < ratio < 1.1, f"{obj.class_name}: rendered / expected radiance {ratio:.3f}"
        assert correlation > 0.8, f"{obj.class_name}: texture pattern correlation {correlation:.3f} (flipped UVs?)"


@pytest.mark.slow
def test_two_dice_grow_the_pool_and_a_later_single_die_hides_the_other(renderer, registry):
    first, second, _ = _three_objects(registry)
    two = renderer.render(_spec([first, second]))
    assert set(np.unique(two.instance_ids).tolist()) == {0, 1, 2}
    one = renderer.render(_spec([first]))
    assert set(np.unique(one.instance_ids).tolist()) == {0, 1}
    where_second_was = two.instance_ids == 2
    assert one.alpha[where_second_was].max() == 0.0 and one.rgb[where_second_was].max() == 0.0
    np.testing.assert_array_equal(one.instance_ids == 1, two.instance_ids == 1)


@pytest.mark.slow
def test_rendering_specs_in_a_row_reuses_the_scene(renderer, registry):
    objects = _three_objects(registry)
    specs = [_spec(objects, seed=0), _spec(objects[:1], seed=1), _spec(objects[::-1], seed=2)]
    renderer.render(specs[0])
    counts = renderer.scene_counts()
    for spec in specs:
        renderer.render(spec)
        assert renderer.scene_counts() == counts


@pytest.mark.slow
def test_unused_lights_stay_in_the_scene_at_zero_power_and_add_nothing(renderer, registry):
    # Cycles leaks memory each time a light leaves and re-enters its scene (hide_render), so an
    # unused pool light stays in at zero power; it must then contribute nothing to the image.
    objects = _three_objects(registry)[:1]
    one = (LightSpec(position=(0.2, -0.3, 0.0), power_w=8.0),)
    three = one + (
        LightSpec(position=(-0.2, 0.3, 0.0), power_w=30.0),
        LightSpec(position=(0.0, 0.4, 0.1), power_w=30.0),
    )
    before = renderer.render(_spec(objects, lights=one, seed=3))
    renderer.render(_spec(objects, lights=three, seed=4))
    after = renderer.render(_spec(objects, lights=one, seed=3))
    lights = [o for o in renderer._scene.objects if o.type == "LIGHT"]
    assert len(lights) >= 3
    assert not any(o.hide_render for o in lights)
    assert sorted(o.data.energy for o in lights)[:-1] == [0.0] * (len(lights) - 1)
    np.testing.assert_allclose(after.rgb, before.rgb, atol=1e-6)
    np.testing.assert_array_equal(after.instance_ids, before.instance_ids)


@pytest.mark.slow
def test_memory_stays_flat_over_a_hundred_renders(renderer, registry):
    objects = _three_objects(registry)
    rng = np.random.default_rng(0)
    tiny_K = (40.0, 0.0, 15.5, 0.0, 40.0, 11.5, 0.0, 0.0, 1.0)

    def tiny(i: int) -> SceneSpec:
        chosen = [objects[j] for j in sorted(rng.choice(3, size=1 + i % 3, replace=False))]
        lights = (LightSpec((0.2, -0.3, 0.0), 8.0),) * (i % 3)
        return _spec(chosen, K=tiny_K, size=(32, 24), samples=1, lights=lights, seed=i)

    for i in range(10):
        renderer.render(tiny(i))
    before, counts = _rss_mb(), renderer.scene_counts()
    for i in range(100):
        renderer.render(tiny(10 + i))
    growth = _rss_mb() - before
    print(f"RSS {before:.1f} MB -> {before + growth:.1f} MB over 100 renders")
    assert growth < 50.0, f"RSS grew by {growth:.1f} MB over 100 renders"
    assert renderer.scene_counts() == counts


@pytest.mark.slow
@pytest.mark.parametrize("fx, fy", [(200.0, 260.0), (250.0, 190.0)])
def test_non_square_pixels_still_match_the_rasteriser(renderer, registry, tmp_path, fx, fy):
    K2 = (fx, 0.0, 71.3, 0.0, fy, 64.8, 0.0, 0.0, 1.0)
    spec = _spec(_three_objects(registry)[:2], K=K2)
    _assert_masks_match(renderer.render(spec), registry, spec, tmp_path)


@pytest.mark.slow
def test_material_jitter_is_per_instance(renderer, registry):
    first, second, _ = _three_objects(registry)
    shifted = dataclasses.replace(second, R=first.R, material=MaterialSpec(hue_shift=0.33, value_scale=0.5))
    plain = dataclasses.replace(second, R=first.R)
    a = renderer.render(_spec([first, plain]))
    b = renderer.render(_spec([first, shifted]))
    np.testing.assert_allclose(a.rgb[a.instance_ids == 1].mean(0), b.rgb[b.instance_ids == 1].mean(0), rtol=0.05)
    plain_rgb, shifted_rgb = a.rgb[a.instance_ids == 2].mean(0), b.rgb[b.instance_ids == 2].mean(0)
    assert shifted_rgb.sum() < 0.8 * plain_rgb.sum()  # value halved
    assert np.argmax(plain_rgb) == 0 and np.argmax(shifted_rgb) == 1  # warm wood turned green


PATCH_COLOURS = np.array([[200, 60, 40], [40, 160, 90], [90, 110, 220], [230, 200, 80]], dtype=np.uint8)


def _colour_patches(folder: Path) -> ObjectSpec:
    """An object of flat squares side by side, one vertex colour each, 0.15 m in front of
    the camera, facing it (PATCH_COLOURS, left to right)."""
    from synthgen.assets.mesh import AssetMesh, save_asset_mesh

    side, gap = 0.02, 0.006
    vertices, faces = [], []
    for k in range(len(PATCH_COLOURS)):
        x0, base = k * (side + gap), 4 * k
        vertices += [(x0, 0.0, 0.0), (x0 + side, 0.0, 0.0), (x0 + side, side, 0.0), (x0, side, 0.0)]
        faces += [(base, base + 2, base + 1), (base, base + 3, base + 2)]
    v = np.array(vertices)
    v -= (v.min(axis=0) + v.max(axis=0)) / 2
    save_asset_mesh(folder, AssetMesh(v, np.array(faces), vertex_colors=np.repeat(PATCH_COLOURS, 4, axis=0)))
    return ObjectSpec(1, "colour_patches", 1, str(folder), tuple(np.eye(3).ravel()), (0.0, 0.0, 0.15))


def _patch_means(result) -> np.ndarray:
    """(patches, 3) mean linear rgb over each patch's interior, patches ordered by u."""
    from scipy.ndimage import binary_erosion, label

    labels, n = label(binary_erosion(result.instance_ids == 1, iterations=3))
    assert n == len(PATCH_COLOURS)
    order = np.argsort([np.nonzero(labels == i)[1].mean() for i in range(1, n + 1)])
    return np.array([result.rgb[labels == i + 1].mean(axis=0) for i in order])


@pytest.mark.slow
@pytest.mark.parametrize(
    "hue_shift, saturation_scale, value_scale", [(0.1, 0.7, 0.8), (-0.3, 1.3, 1.1), (0.25, 1.0, 1.3)]
)
def test_blender_hsv_node_applies_the_documented_jitter_and_agrees_with_the_numpy_one(
    renderer, tmp_path, hue_shift, saturation_scale, value_scale
):
    """Blender's base colour is (value_scale * adjust_hsv(linear(c) ** (1 / 2.2), hue_shift,
    saturation_scale)) ** 2.2 (blender.py, "Material jitter": V' = V * Value, not clipped),
    within 0.025 of the numpy jitter srgb_to_linear(adjust_hsv(c, ...)) where V' <= 1 and
    brighter than it where V' > 1."""
    from synthgen.core.colour import adjust_hsv, srgb_to_linear

    patches = _colour_patches(tmp_path / "patches")
    matte = MaterialSpec(roughness=1.0, specular=0.0)
    jitter = dataclasses.replace(matte, hue_shift=hue_shift, saturation_scale=saturation_scale, value_scale=value_scale)
    # Uniform ambient light only, purely diffuse, flat patches: radiance = ambient x albedo.
    plain_spec = _spec([dataclasses.replace(patches, material=matte)], samples=32, lights=())
    plain_spec = dataclasses.replace(plain_spec, ambient=0.5)
    jitter_spec = dataclasses.replace(plain_spec, objects=(dataclasses.replace(patches, material=jitter),))
    plain, jittered = _patch_means(renderer.render(plain_spec)), _patch_means(renderer.render(jitter_spec))
    albedo = srgb_to_linear(PATCH_COLOURS).astype(np.float64)
    np.testing.assert_allclose(plain / 0.5, albedo, rtol=2e-3, atol=5e-4)
    encoded = albedo ** (1 / 2.2)
    documented = (value_scale * adjust_hsv(encoded, hue_shift, saturation_scale)) ** 2.2
    np.testing.assert_allclose(jittered / 0.5, documented, rtol=2e-3, atol=5e-4)
    numpy_jitter = srgb_to_linear(adjust_hsv(PATCH_COLOURS / 255.0, hue_shift, saturation_scale, value_scale))
    within = encoded.max(axis=1) * value_scale <= 1.0
    np.testing.assert_allclose(jittered[within] / 0.5, numpy_jitter[within], atol=0.025)
    assert np.all((jittered[~within] / 0.5).max(axis=1) > 1.01 * numpy_jitter[~within].max(axis=1))


@pytest.mark.slow
def test_compositor_exrs_hold_exact_ids_and_the_planes_depth(renderer, tmp_path, monkeypatch):
    """The EXRs Blender's compositor writes, as the backend reads them (read_exr, OpenImageIO):
    RGBA colour; Object Index as exact integers; Depth the z of two planes facing the camera,
    1e10 where no surface is hit. The RenderResult holds the same ids and depth (0 off objects)."""
    import synthgen.render.blender as blender

    read, files = blender.read_exr, {}

    def keep(path):
        planes = read(path)
        files[Path(path).stem.rstrip("0123456789")] = planes  # a frame number may be appended
        return planes

    monkeypatch.setattr(blender, "read_exr", keep)
    near = dataclasses.replace(_colour_patches(tmp_path / "patches"), instance_id=7, t=(0.0, -0.015, 0.15))
    far = dataclasses.replace(near, instance_id=300, t=(0.0, 0.03, 0.3))
    result = renderer.render(_spec([near, far]))
    assert sorted(files) == ["depth", "ids", "rgba"]
    assert sorted(files["rgba"]) == ["A", "B", "G", "R"] and list(files["ids"]) == list(files["depth"]) == ["V"]
    for plane in (*files["rgba"].values(), files["ids"]["V"], files["depth"]["V"]):
        assert plane.shape == (H, W) and plane.dtype == np.float32
    ids, depth = files["ids"]["V"], files["depth"]["V"]
    assert set(np.unique(ids).tolist()) == {0.0, 7.0, 300.0}  # stored exactly, not rounded by us
    assert (ids == 7).sum() > 2000 and (ids == 300).sum() > 500
    np.testing.assert_allclose(depth[ids == 7], 0.15, rtol=1e-6)
    np.testing.assert_allclose(depth[ids == 300], 0.3, rtol=1e-6)
    assert np.all(depth[ids == 0] == np.float32(1e10))
    np.testing.assert_array_equal(result.instance_ids, ids.astype(np.uint16))
    np.testing.assert_array_equal(result.depth, np.where(ids > 0, depth, np.float32(0.0)))
    rgba = files["rgba"]
    np.testing.assert_array_equal(result.rgb, np.stack([rgba["R"], rgba["G"], rgba["B"]], axis=-1))
    from scipy.ndimage import binary_erosion

    inside = binary_erosion(ids == 7, iterations=2)  # edge pixels are partly covered
    assert inside.sum() > 1000 and np.all(rgba["A"][inside] == 1.0)
    np.testing.assert_array_equal(result.alpha, np.clip(rgba["A"], 0.0, 1.0))


@pytest.mark.slow
def test_denoiser_touches_colour_only(renderer, registry):
    objects = _three_objects(registry)
    noisy = renderer.render(_spec(objects, samples=4))
    clean = renderer.render(_spec(objects, samples=4, denoise=True))
    assert clean.info["denoise"] is True
    np.testing.assert_array_equal(clean.instance_ids, noisy.instance_ids)
    np.testing.assert_array_equal(clean.depth, noisy.depth)
    assert not np.array_equal(clean.rgb, noisy.rgb)


@pytest.mark.slow
def test_blender_log_lines_stay_off_stdout(renderer, registry, capfd):
    renderer.render(_spec(_three_objects(registry)[:1]))
    out = capfd.readouterr().out
    assert "Saved:" not in out and "Fra:" not in out


@pytest.mark.slow
def test_missing_mesh_folder_is_named_in_the_error(renderer, registry, tmp_path):
    missing = tmp_path / "no_such_class"
    obj = dataclasses.replace(_three_objects(registry)[0], mesh_folder=str(missing))
    with pytest.raises(RenderError, match="no_such_class"):
        renderer.render(_spec([obj]))


@pytest.mark.slow
def test_missing_texture_is_named_in_the_error(renderer, registry, tmp_path):
    folder = tmp_path / "die_without_texture"
    folder.mkdir()
    shutil.copy(Path(_three_objects(registry)[0].mesh_folder) / "mesh.ply", folder / "mesh.ply")
    obj = dataclasses.replace(_three_objects(registry)[0], mesh_folder=str(folder))
    with pytest.raises(FileNotFoundError, match=r"texture\.png"):
        renderer.render(_spec([obj]))


@pytest.mark.slow
def test_naive_baseline_agrees_and_the_renderer_recovers_after_its_reset(renderer, registry):
    from bench.naive_blender import naive_render

    spec = _spec(_three_objects(registry)[:2])
    rgb, ids, depth, seconds = naive_render(spec)  # resets Blender to factory settings
    assert seconds > 0 and rgb.shape == (H, W, 3)
    result = renderer.render(spec)  # must rebuild its scene, not use freed objects
    np.testing.assert_array_equal(ids, result.instance_ids)
    np.testing.assert_allclose(depth, result.depth, atol=1e-5)
    on = ids > 0
    np.testing.assert_allclose(rgb[on].mean(0), result.rgb[on].mean(0), rtol=0.15)
