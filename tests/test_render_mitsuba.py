"""The Mitsuba backend against our own exact rasteriser: ids, depth, colour, camera model.

Real renders, small (160x120, a few samples), marked slow. On a failed comparison the
test writes the rendered mask, the reference and their difference under tmp_path.
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from synthgen.assets.mesh import sample_texture
from synthgen.core.colour import adjust_hsv, srgb_to_linear
from synthgen.core.geometry import project_points, transform_points
from synthgen.core.raster import zbuffer
from synthgen.core.silhouette import silhouette
from synthgen.render.base import RenderError
from synthgen.render.factory import make_renderer
from synthgen.render.mitsuba import MitsubaRenderer, _palette, _sphere_may_be_seen, camera_geometry
from synthgen.render.mitsuba_variants import VARIANT_ENV, VariantVerdicts, choose_variant
from synthgen.scene.spec import CameraSpec, LightSpec, MaterialSpec, ObjectSpec, RenderSettings, SceneSpec

W, H = 160, 120
LIGHTS = (LightSpec((0.3, -0.5, 0.0), 30.0, radius_m=0.05), LightSpec((-0.2, -0.3, 0.1), 10.0, radius_m=0.0))


def _camera(fx: float = 200.0, fy: float = 200.0, cx: float = 79.5, cy: float = 59.5) -> CameraSpec:
    return CameraSpec(W, H, (fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0))


def _object(registry, k: int, name: str, t, euler_deg, material: MaterialSpec | None = None) -> ObjectSpec:
    info = registry.get(name)
    R = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    return ObjectSpec(
        k, name, info.class_id, str(registry.mesh_folder(info)), tuple(R.ravel()), tuple(t), material or MaterialSpec()
    )


def _spec(camera: CameraSpec, objects, samples: int = 8, ambient: float = 0.2, lights=LIGHTS) -> SceneSpec:
    return SceneSpec(camera, tuple(objects), lights=lights, ambient=ambient, render=RenderSettings(samples=samples))


def _scene_objects(registry) -> list[ObjectSpec]:
    """Two dice of the same class and a zebra, apart in the image (none occludes another)."""
    return [
        _object(registry, 1, "die", (0.025, 0.012, 0.12), (30, 40, 10)),
        _object(registry, 2, "die", (-0.03, -0.02, 0.14), (-10, 70, 30)),
        _object(registry, 3, "zebra_parent", (-0.02, 0.06, 0.6), (100, 20, 0)),
    ]


def _reference(registry, obj: ObjectSpec, camera: CameraSpec) -> tuple[np.ndarray, np.ndarray, tuple]:
    """Exact silhouette (H, W) bool, z at pixel centres (H, W) (0 outside), and the raster
    (face, bary, camera points, faces) of the welded mesh."""
    mesh = registry.mesh(obj.class_name)
    v, f = mesh.welded()
    R, t, K = obj.R_array, obj.t_array, camera.K_array
    mask = silhouette(v, f, R, t, K, (camera.width, camera.height), closed=True).image_mask()
    pts = transform_points(v, R, t)
    uv = project_points(pts, K)
    face, bary = zbuffer(uv[f], pts[:, 2][f], (camera.height, camera.width))
    inv_z = np.einsum("hwj,hwj->hw", bary, 1.0 / pts[:, 2][f][np.maximum(face, 0)])
    z = np.where(face >= 0, 1.0 / np.where(face >= 0, inv_z, 1.0), 0.0)
    return mask, z, (face, bary)


def _visible_barycentrics(result, mesh, obj: ObjectSpec, cam: CameraSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of instance 1 fully covered in the render, with the reference z-buffer's face per pixel
    and perspective-correct barycentric weights: (inside (H, W) bool, faces (n,), weights (n, 3))."""
    pts = transform_points(mesh.vertices, obj.R_array, obj.t_array)
    uvp = project_points(pts, cam.K_array)
    face, bary = zbuffer(uvp[mesh.faces], pts[:, 2][mesh.faces], (cam.height, cam.width))
    inside = (result.instance_ids == 1) & (face >= 0) & (result.alpha > 0.999)
    fi, b = face[inside], bary[inside]
    w = b / pts[:, 2][mesh.faces[fi]]
    return inside, fi, w / w.sum(axis=1, keepdims=True)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _save_masks(tmp_path: Path, name: str, mine: np.ndarray, ref: np.ndarray) -> Path:
    from PIL import Image

    out = tmp_path / f"{name}.png"
    diff = np.stack([mine & ~ref, mine & ref, ref & ~mine], axis=-1).astype(np.uint8) * 255
    row = np.concatenate([np.repeat(mine[..., None], 3, 2) * 255, np.repeat(ref[..., None], 3, 2) * 255, diff], 1)
    Image.fromarray(row.astype(np.uint8)).save(out)
    return out


def _assert_masks_match(tmp_path: Path, registry, result, spec: SceneSpec, min_iou: float = 0.97) -> None:
    refs = [_reference(registry, o, spec.camera)[0] for o in spec.objects]
    assert not np.any(np.sum(refs, axis=0) > 1), "test scene: reference silhouettes overlap"
    for obj, ref in zip(spec.objects, refs, strict=True):
        assert ref.sum() >= 300, f"test scene: {obj.class_name} covers only {ref.sum()} px"
        mine = result.instance_ids == obj.instance_id
        iou = _iou(mine, ref)
        if iou < min_iou:
            path = _save_masks(tmp_path, f"mask_{obj.instance_id}", mine, ref)
            pytest.fail(f"instance {obj.instance_id} ({obj.class_name}): IoU {iou:.3f} < {min_iou} (see {path})")


@pytest.fixture(scope="module")
def renderer():
    r = MitsubaRenderer()
    yield r
    r.close()


@pytest.fixture(scope="module")
def scene_result(renderer, registry):
    spec = _spec(_camera(), _scene_objects(registry))
    return spec, renderer.render(spec)


# ------------------------------------------------------------------ no rendering


def test_camera_geometry_maps_principal_point_to_film_offsets():
    geo = camera_geometry(_camera(230.0, 180.0, 60.3, 70.8))
    assert geo.fov_x_deg == pytest.approx(np.degrees(2 * np.arctan(W / (2 * 230.0))))
    assert geo.principal_point_offset == pytest.approx(((79.5 - 60.3) / W, (59.5 - 70.8) / H))
    assert np.allclose(geo.world_from_opencv, np.diag([1.0, 180.0 / 230.0, 1.0]))
    assert np.allclose(geo.sensor_to_world[:3, :3], np.diag([-1.0, -1.0, 1.0]))  # 180 degrees about z
    assert camera_geometry(_camera()).principal_point_offset == (0.0, 0.0)


def test_camera_geometry_rejects_skew():
    with pytest.raises(ValueError, match=r"camera\.K"):
        camera_geometry(CameraSpec(W, H, (200.0, 1.0, 79.5, 0.0, 200.0, 59.5, 0.0, 0.0, 1.0)))


def test_hsv_jitter_is_identity_at_defaults_and_rotates_hue():
    jitter_hsv = adjust_hsv  # the one HSV jitter the backend applies to textures
    rgb = np.random.default_rng(0).random((50, 3)).astype(np.float32)
    assert np.allclose(jitter_hsv(rgb, 0.0, 1.0, 1.0), rgb, atol=1e-6)
    assert np.allclose(jitter_hsv(rgb, 1.0, 1.0, 1.0), rgb, atol=1e-5)
    assert np.allclose(jitter_hsv(np.array([1.0, 0.0, 0.0]), 1 / 3, 1.0, 1.0), [0.0, 1.0, 0.0], atol=1e-6)
    assert np.allclose(jitter_hsv(np.array([0.8, 0.4, 0.4]), 0.0, 0.0, 0.5), [0.4, 0.4, 0.4], atol=1e-6)


def test_srgb_decoding_matches_the_standard():
    assert srgb_to_linear(np.array([0.0, 0.04045, 0.5, 1.0])) == pytest.approx(
        [0.0, 0.04045 / 12.92, 0.21404, 1.0], abs=1e-5
    )


def test_lights_inside_the_view_are_never_spheres():
    cam = _camera()
    assert _sphere_may_be_seen(np.array([0.0, 0.0, 1.0]), 0.05, cam)
    assert _sphere_may_be_seen(np.array([0.0, 0.0, 0.01]), 0.05, cam)  # the eye is inside
    assert not _sphere_may_be_seen(np.array([0.3, -0.5, 0.0]), 0.05, cam)
    assert not _sphere_may_be_seen(np.array([0.0, 0.0, -1.0]), 0.05, cam)
    assert not _sphere_may_be_seen(np.array([1.0, 0.0, 1.0]), 0.05, cam)


def test_variant_from_environment_overrides_the_automatic_choice(monkeypatch):
    monkeypatch.setenv(VARIANT_ENV, "scalar_rgb")
    assert choose_variant() == "scalar_rgb"
    monkeypatch.setenv(VARIANT_ENV, "no_such_variant")
    with pytest.raises(RenderError, match="no_such_variant"):
        choose_variant()


def test_probes_of_all_candidates_start_at_once_and_a_child_given_the_verdicts_does_not_probe(monkeypatch):
    import synthgen.render.mitsuba_variants as variants

    started, waited = [], []

    class FakeProbe:
        def __init__(self, cmd, **kwargs):
            self.variant = cmd[-1].split("set_variant(")[1].split(")")[0].strip("'")
            started.append(self.variant)
            self.returncode = 0 if self.variant == "llvm_ad_rgb" else 1

        def communicate(self, timeout=None):
            waited.append((self.variant, list(started)))
            return ("variant-ok" if self.returncode == 0 else "", "" if self.returncode == 0 else "no GPU")

    monkeypatch.setattr(variants, "_probes", {})  # restored afterwards: the verdicts below are fakes
    monkeypatch.delenv(VARIANT_ENV, raising=False)
    monkeypatch.setattr(variants.subprocess, "Popen", FakeProbe)
    monkeypatch.setattr("mitsuba.variants", lambda: ["scalar_rgb", "llvm_ad_rgb", "cuda_ad_rgb"])
    assert choose_variant() == "llvm_ad_rgb"
    # Both probes were running before the first verdict was waited for.
    assert waited[0] == ("cuda_ad_rgb", ["cuda_ad_rgb", "llvm_ad_rgb"])
    verdicts = variants.settle_variant_probes()
    assert {v.variant: v.works for v in verdicts.verdicts} == {"cuda_ad_rgb": False, "llvm_ad_rgb": True}
    assert "no GPU" in verdicts.of("cuda_ad_rgb").why

    # A child process (nothing probed yet) given the verdicts chooses by them without probing.
    monkeypatch.setattr(variants, "_probes", {})

    class NoProbe:
        def __init__(self, *args, **kwargs):
            pytest.fail("probed again")

    monkeypatch.setattr(variants.subprocess, "Popen", NoProbe)
    assert choose_variant(known=verdicts) == "llvm_ad_rgb"
    no_llvm = VariantVerdicts((verdicts.of("cuda_ad_rgb"), replace(verdicts.of("llvm_ad_rgb"), works=False)))
    assert choose_variant(known=no_llvm) == "scalar_rgb"
    with pytest.raises(RenderError, match=r"llvm_ad_rgb.*does not work here: a reason"):
        choose_variant("llvm_ad_rgb", VariantVerdicts((variants.VariantVerdict("llvm_ad_rgb", False, "a reason"),)))


# ------------------------------------------------------------------- rendering


def _libllvm19_installed() -> bool:
    if shutil.which("dpkg") is None:
        return False
    return subprocess.run(["dpkg", "-s", "libllvm19"], capture_output=True).returncode == 0


@pytest.mark.slow
def test_variant_is_reported_and_is_llvm_when_libllvm19_is_installed(renderer, scene_result):
    _, result = scene_result
    info = result.info
    assert info["renderer"] == "mitsuba" == result.renderer
    assert info["variant"] == renderer.variant
    assert info["samples"] == 8
    assert 0 < info["render_seconds"] <= info["total_seconds"]
    assert info["mitsuba_version"].startswith("3.")
    if _libllvm19_installed():
        # cuda_ad_rgb is rightly preferred where a GPU works; otherwise LLVM must be used
        assert info["variant"] in ("llvm_ad_rgb", "cuda_ad_rgb")


@pytest.mark.slow
def test_instance_masks_match_the_exact_rasteriser(tmp_path, registry, scene_result):
    spec, result = scene_result
    _assert_masks_match(tmp_path, registry, result, spec)


@pytest.mark.slow
def test_ids_are_sampled_at_pixel_centres(tmp_path, registry, scene_result):
    # A half-pixel shift of the sampling grid already drops the IoU to 0.90-0.97 here.
    spec, result = scene_result
    _assert_masks_match(tmp_path, registry, result, spec, min_iou=0.99)


@pytest.mark.slow
def test_two_instances_of_one_class_get_their_own_ids(scene_result):
    spec, result = scene_result
    assert spec.objects[0].class_name == spec.objects[1].class_name
    counts = np.bincount(result.instance_ids.ravel(), minlength=4)
    assert result.instance_ids.dtype == np.uint16
    assert set(np.unique(result.instance_ids)) == {0, 1, 2, 3}
    assert counts[1] > 300 and counts[2] > 300


@pytest.mark.slow
def test_depth_is_z_along_the_optical_axis(registry, scene_result):
    spec, result = scene_result
    assert result.depth.dtype == np.float32
    assert np.all(result.depth[result.instance_ids == 0] == 0)
    for obj in spec.objects:
        _, z_ref, _ = _reference(registry, obj, spec.camera)
        both = (result.instance_ids == obj.instance_id) & (z_ref > 0)
        err = np.abs(result.depth[both] - z_ref[both])
        assert np.median(err) < 1e-3, f"{obj.class_name}: median depth error {np.median(err) * 1e3:.2f} mm"
        # Ray length would differ from z by z (1 / cos - 1): over a millimetre off-axis.
        assert np.all(result.depth[both] > 0)


@pytest.mark.slow
def test_alpha_and_rgb_cover_the_objects_and_nothing_else(scene_result):
    from scipy.ndimage import binary_dilation, binary_erosion

    _, result = scene_result
    assert result.rgb.shape == (H, W, 3) and result.rgb.dtype == np.float32
    assert result.alpha.shape == (H, W) and result.alpha.dtype == np.float32
    assert result.alpha.min() >= 0.0 and result.alpha.max() <= 1.0
    objects = result.instance_ids > 0
    inner = binary_erosion(objects, iterations=2)
    outer = ~binary_dilation(objects, iterations=3)
    assert np.median(result.alpha[inner]) > 0.99 and result.alpha[inner].min() > 0.9
    assert result.alpha[outer].max() < 1e-3 and np.abs(result.rgb[outer]).max() < 1e-3
    assert result.rgb[inner].mean(axis=1).min() > 0.0
    assert result.rgb[inner].mean() > 0.05


@pytest.mark.parametrize("fx, fy, cx, cy", [(230.0, 180.0, 60.3, 70.8), (180.0, 240.0, 95.0, 45.0)])
@pytest.mark.slow
def test_off_centre_principal_point_and_unequal_focal_lengths_keep_masks_exact(
    tmp_path, renderer, registry, fx, fy, cx, cy
):
    spec = _spec(_camera(fx, fy, cx, cy), _scene_objects(registry), samples=4)
    _assert_masks_match(tmp_path, registry, renderer.render(spec), spec)


@pytest.mark.slow
def test_scalar_variant_gives_the_same_masks(tmp_path, registry):
    spec = _spec(_camera(230.0, 180.0, 60.3, 70.8), _scene_objects(registry), samples=4)
    scalar = MitsubaRenderer("scalar_rgb")
    result = scalar.render(spec)
    assert result.info["variant"] == "scalar_rgb"
    _assert_masks_match(tmp_path, registry, result, spec)


@pytest.mark.slow
def test_die_texture_is_upright_and_decoded_from_srgb(renderer, registry):
    # Uniform white light and a matte material: radiance ~ albedo (linear texture colour).
    cam = _camera(400.0, 400.0)
    obj = _object(registry, 1, "die", (0.0, 0.0, 0.08), (30, 40, 10), MaterialSpec(roughness=1.0, specular=0.0))
    result = renderer.render(_spec(cam, [obj], samples=16, ambient=1.0, lights=()))
    mesh = registry.mesh("die")  # unwelded: texture lookup needs the UVs of each face
    inside, fi, w = _visible_barycentrics(result, mesh, obj, cam)
    uv = np.einsum("kj,kjc->kc", w, mesh.uv[mesh.faces[fi]])
    got = result.rgb[inside].mean(axis=1)
    expected = srgb_to_linear(sample_texture(mesh.texture, uv) / 255.0).mean(axis=1)
    flipped = srgb_to_linear(sample_texture(mesh.texture, uv * [1, -1] + [0, 1]) / 255.0).mean(axis=1)
    assert inside.sum() > 3000
    assert np.corrcoef(got, expected)[0, 1] > 0.85
    assert np.corrcoef(got, flipped)[0, 1] < 0.6
    assert 0.8 < np.median(got / expected) < 1.3  # undecoded sRGB would read ~1.6
    r, g, b_ = np.median(result.rgb[inside], axis=0)
    assert r > g > b_, "die should look like light wood"


def test_a_new_mesh_holds_the_vertex_colours_it_was_given(renderer):
    """new_mesh hands add_attribute a numpy buffer (a JIT Float is copied per element):
    the attribute must still hold exactly the colours, in vertex order."""
    colors = np.random.default_rng(4).random((7, 3)).astype(np.float32)
    arrays = {
        "vertex_positions": np.random.default_rng(5).random(21).astype(np.float32),
        "faces": np.array([0, 1, 2, 2, 3, 4], dtype=np.uint32),
    }
    mesh = renderer.new_mesh("colours", arrays, vertex_color=colors.astype(np.float64))
    held = np.array(renderer.mi.traverse(mesh)["vertex_color"], dtype=np.float32)
    np.testing.assert_array_equal(held, colors.ravel())


@pytest.mark.slow
def test_vertex_colours_render_in_linear_light_with_dark_and_light_stripes(renderer, registry):
    cam = _camera()
    obj = _object(registry, 1, "zebra_parent", (0.0, 0.0, 0.3), (100, 20, 0), MaterialSpec(roughness=1.0, specular=0.0))
    result = renderer.render(_spec(cam, [obj], samples=16, ambient=1.0, lights=()))
    mesh = registry.mesh("zebra_parent")
    inside, fi, w = _visible_barycentrics(result, mesh, obj, cam)
    linear = srgb_to_linear(mesh.vertex_colors / 255.0)
    expected = np.einsum("kj,kjc->kc", w, linear[mesh.faces[fi]]).mean(axis=1)
    got = result.rgb[inside].mean(axis=1)
    assert inside.sum() > 1000
    assert np.percentile(got, 10) < 0.1 and np.percentile(got, 90) > 0.4  # black and white stripes
    assert np.corrcoef(got, expected)[0, 1] > 0.8
    assert 0.8 < np.median(got / np.maximum(expected, 1e-3)) < 1.3


@pytest.mark.slow
def test_material_jitter_changes_colour_not_coverage(renderer, registry):
    cam = _camera()
    plain = _object(registry, 1, "die", (0.0, 0.0, 0.1), (30, 40, 10))
    shifted = _object(registry, 1, "die", (0.0, 0.0, 0.1), (30, 40, 10), MaterialSpec(hue_shift=0.5, value_scale=0.6))
    a = renderer.render(_spec(cam, [plain], samples=4))
    b = renderer.render(_spec(cam, [shifted], samples=4))
    assert np.array_equal(a.instance_ids, b.instance_ids)
    inside = a.instance_ids == 1
    mean_a, mean_b = a.rgb[inside].mean(axis=0), b.rgb[inside].mean(axis=0)
    assert mean_a[0] > mean_a[2] and mean_b[2] > mean_b[0]  # wood turns blue-ish
    assert mean_b.sum() < mean_a.sum()


@pytest.mark.slow
def test_a_light_in_view_does_not_enter_the_image(renderer, registry):
    cam = _camera()
    light = LightSpec((0.0, 0.0, 0.5), 5.0, radius_m=0.03)  # would cover the image centre as a sphere
    obj = _object(registry, 1, "die", (0.03, 0.02, 0.12), (30, 40, 10))
    result = renderer.render(_spec(cam, [obj], samples=4, lights=(light,)))
    assert result.alpha[50:70, 70:90].max() < 1e-3
    assert result.rgb[result.instance_ids == 1].mean() > 0.0


@pytest.mark.slow
def test_missing_mesh_folder_is_named(renderer, registry, tmp_path):
    obj = _object(registry, 1, "die", (0.0, 0.0, 0.1), (0, 0, 0))
    missing = ObjectSpec(1, "die", obj.class_id, str(tmp_path / "nowhere"), obj.R, obj.t)
    with pytest.raises(FileNotFoundError, match=r"objects\[0\].*nowhere/mesh.ply"):
        renderer.render(_spec(_camera(), [missing]))


@pytest.mark.slow
def test_a_failing_render_raises_render_error_naming_backend_and_variant(renderer, registry, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("out of memory")

    monkeypatch.setattr(renderer._mi, "render", broken)
    spec = _spec(_camera(), [_object(registry, 1, "die", (0.0, 0.0, 0.1), (0, 0, 0))])
    with pytest.raises(RenderError, match=rf"mitsuba \({renderer.variant}\).*out of memory"):
        renderer.render(spec)


@pytest.mark.slow
def test_factory_builds_the_mitsuba_backend():
    r = make_renderer("mitsuba")
    assert r.name == "mitsuba"
    r.close()


@pytest.mark.slow
def test_kept_meshes_render_a_small_spec_after_a_big_one_as_a_fresh_renderer_does(renderer, registry):
    # The module's renderer has posed three objects under two lights (one a point light), so
    # it holds mesh copies this spec does not use: a copy left in the scene, a stale pose or
    # colour, or a light carried over would show in the ids, the alpha or the brightness.
    cam = _camera()
    renderer.render(_spec(cam, _scene_objects(registry), samples=4))
    small = _spec(cam, [_object(registry, 1, "die", (0.01, 0.0, 0.11), (5, 60, 20), MaterialSpec(hue_shift=0.3))],
                  samples=16, ambient=0.0, lights=(LightSpec((0.2, -0.4, 0.05), 20.0, radius_m=0.05),))  # fmt: skip
    kept = renderer.render(small)
    fresh_renderer = MitsubaRenderer()
    try:
        fresh = fresh_renderer.render(small)
    finally:
        fresh_renderer.close()
    assert np.array_equal(kept.instance_ids, fresh.instance_ids)
    assert np.array_equal(kept.depth, fresh.depth)
    inside = fresh.instance_ids == 1
    assert inside.sum() > 1000 and set(np.unique(kept.instance_ids)) == {0, 1}
    assert kept.alpha[~inside].max() <= fresh.alpha[~inside].max() + 1e-6  # nothing else in view
    for c in range(3):
        ratio = kept.rgb[inside][:, c].mean() / fresh.rgb[inside][:, c].mean()
        assert 0.95 < ratio < 1.05, f"channel {c}: kept / fresh {ratio:.3f}: a stale colour or light"


# Light mixes of one spec's objects: spheres only, a point and a sphere, points only, none
# besides the ambient; with ambient or without. (A sphere light out of view stays a sphere.)
_SPHERE_A, _SPHERE_B = (
    LightSpec((0.3, -0.5, 0.0), 30.0, radius_m=0.05),
    LightSpec((-0.4, 0.2, -0.1), 20.0, radius_m=0.03),
)
_POINT_A, _POINT_B = LightSpec((-0.2, -0.3, 0.1), 10.0, radius_m=0.0), LightSpec((0.1, 0.3, 0.05), 15.0, radius_m=0.0)
_LIGHT_MIXES = [((_POINT_A, _SPHERE_A), 0.2), ((_SPHERE_A, _SPHERE_B), 0.0), ((_POINT_A, _POINT_B), 0.3),
                ((_SPHERE_B,), 0.0), ((_POINT_B, _POINT_A, _SPHERE_B), 0.1)]  # fmt: skip


@pytest.mark.slow
def test_every_mix_of_lights_renders_with_one_compiled_kernel_layout(registry):
    """The kept scene's emitters have a fixed layout (dormant slots): once both kinds have
    been seen, a new mix of point and sphere lights, or an image without ambient, compiles
    no new kernel."""
    import drjit as dr

    r = MitsubaRenderer()
    objects = [_object(registry, 1, "die", (0.0, 0.0, 0.12), (30, 40, 10))]
    try:
        r.render(_spec(_camera(), objects, samples=2, lights=_LIGHT_MIXES[0][0], ambient=_LIGHT_MIXES[0][1]))
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        dr.kernel_history()
        compiled = []
        for lights, ambient in _LIGHT_MIXES[1:]:
            r.render(_spec(_camera(), objects, samples=2, lights=lights, ambient=ambient))
            compiled.append(sum(not k.get("cache_hit", True) for k in dr.kernel_history()))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        r.close()
    assert compiled == [0] * len(compiled)


@pytest.mark.slow
def test_dormant_emitters_leave_the_image_as_the_spec_lights_it(renderer, registry):
    """The kept path (the spec's lights plus dormant ones) against the rebuilt path (the
    spec's lights alone): the same ids, depth and, to the noise, brightness."""
    from synthgen.render.mitsuba import _load_mesh

    cam = _camera()
    objects = [_object(registry, 1, "die", (0.0, 0.005, 0.11), (20, 50, 10), MaterialSpec(hue_shift=0.1))]
    four_points = tuple(LightSpec((0.1 * k - 0.15, -0.3, 0.05 * k), 8.0, radius_m=0.0) for k in range(4))
    for lights, ambient in (_LIGHT_MIXES[0], _LIGHT_MIXES[3], (four_points, 0.1)):  # four: a kind's slots grow
        spec = _spec(cam, objects, samples=32, lights=lights, ambient=ambient)
        kept = renderer.render(spec)
        rgba, ids, depth, _ = renderer._render_rebuilt(
            spec, [_load_mesh(o.mesh_folder, "test") for o in objects], camera_geometry(cam), 32
        )
        assert np.array_equal(kept.instance_ids, ids) and np.array_equal(kept.depth, depth)
        inside = ids == 1
        assert inside.sum() > 1000
        for c in range(3):
            ratio = kept.rgb[inside][:, c].mean() / rgba[..., c][inside].mean()
            assert 0.95 < ratio < 1.05, f"lights {lights}, ambient {ambient}, channel {c}: kept / rebuilt {ratio:.3f}"
    assert len(renderer._pool._light_slots["point"]) == 4  # grown from 3 for the four points


@pytest.mark.slow
def test_mesh_copies_are_made_once_and_reused(registry):
    r = MitsubaRenderer()
    try:
        cam = _camera()
        one = _spec(cam, [_object(registry, 1, "die", (0.0, 0.0, 0.12), (30, 40, 10))], samples=1)
        r.render(one)
        first = dict(r._pool.copies)
        r.render(one)
        assert r._pool.copies == first  # the same copy, posed again
        r.render(_spec(cam, _scene_objects(registry), samples=1))
        assert sorted(r._pool.capacity().values()) == [1, 2]  # two dice, a zebra
        die = next(p for p in r._pool.copies if p in first)
        assert r._pool.copies[die][0] is first[die][0]  # the first die's copy kept
    finally:
        r.close()


@pytest.mark.parametrize("levels", [256, 3])
def test_the_material_palette_is_np_unique_of_the_colour_rows(levels):
    """The packed-code palette equals np.unique(axis=0): the same colours, order and index."""
    rng = np.random.default_rng(levels)
    colors = (rng.integers(0, levels, (20_000, 3)) * (255 // (levels - 1))).astype(np.uint8)
    colors[:3] = [[255, 0, 0], [0, 0, 255], [0, 255, 0]]  # one channel each at its maximum
    palette, index = _palette(colors)
    want, want_index = np.unique(colors, axis=0, return_inverse=True)
    assert palette.dtype == np.uint8
    np.testing.assert_array_equal(palette, want)
    np.testing.assert_array_equal(index, want_index.reshape(-1))
    np.testing.assert_array_equal(palette[index], colors)
