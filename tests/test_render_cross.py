"""The same SceneSpec through both backends: masks agree with each other and with the
mesh projected by K, R, t (an independent rasteriser); depth matches the mesh; and
augmented samples stay pose-exact. Each backend renders in its own process, as the
pipeline's workers do (one renderer per process)."""

from __future__ import annotations

import numpy as np
import pytest

from synthgen.core.geometry import project_points
from synthgen.core.raster import zbuffer
from synthgen.core.silhouette import silhouette
from synthgen.render.factory import run_in_fresh_process
from synthgen.scene.spec import AugmentSpec, CameraSpec, LightSpec, MaterialSpec, ObjectSpec, RenderSettings, SceneSpec

pytestmark = pytest.mark.slow

W, H = 160, 120
K = (200.0, 0.0, 83.5, 0.0, 190.0, 57.0, 0.0, 0.0, 1.0)  # fx != fy, off-centre principal point


def _render(name: str, specs: list[SceneSpec]):
    from synthgen.render.factory import make_renderer

    renderer = make_renderer(name)
    try:
        return [renderer.render(s) for s in specs]
    finally:
        renderer.close()


def render_in_own_process(name: str, specs: list[SceneSpec]):
    return run_in_fresh_process(_render, name, specs, timeout=600)


def rotation(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


@pytest.fixture(scope="module")
def scene(registry):
    die = str(registry.mesh_folder(registry.get("die")))
    zebra = str(registry.mesh_folder(registry.get("zebra_parent")))
    objects = (
        ObjectSpec(1, "die", 1, die, tuple(rotation([1, 2, 0.5], 40).reshape(-1)), (-0.035, -0.01, 0.11)),
        ObjectSpec(2, "die", 1, die, tuple(rotation([0, 1, 1], 70).reshape(-1)), (0.03, 0.025, 0.12)),
        ObjectSpec(
            3, "zebra_parent", 4, zebra, tuple(rotation([1, 0, 0], -100).reshape(-1)), (0.0, -0.04, 0.6),
            MaterialSpec(hue_shift=0.01, roughness=0.6),
        ),
    )  # fmt: skip
    spec = SceneSpec(
        camera=CameraSpec(W, H, K),
        objects=objects,
        lights=(LightSpec((0.2, -0.3, -0.2), 60.0), LightSpec((-0.3, -0.1, 0.0), 30.0, (1.0, 0.8, 0.6))),
        ambient=0.2,
        render=RenderSettings("fast", 8, False),
    )
    geometries = {n: registry.mesh(n).welded() for n in ("die", "zebra_parent")}
    return spec, geometries


@pytest.fixture(scope="module")
def renders(scene):
    spec, _ = scene
    return {name: render_in_own_process(name, [spec])[0] for name in ("blender", "mitsuba")}


def projected_masks_and_depth(spec, geometries):
    """Per-instance full masks and the scene's z-buffered depth, from K, R, t alone."""
    Km = spec.camera.K_array
    masks, tris, depths = {}, [], []
    for o in spec.objects:
        v, f = geometries[o.class_name]
        masks[o.instance_id] = silhouette(v, f, o.R_array, o.t_array, Km, (W, H), True).image_mask()
        cam = v @ o.R_array.T + o.t_array
        tris.append(project_points(cam, Km)[f])
        depths.append(cam[f][..., 2])
    face, bary = zbuffer(np.concatenate(tris), np.concatenate(depths), (H, W))
    all_depth = np.concatenate(depths)
    depth = np.zeros((H, W))
    hit = face >= 0
    depth[hit] = 1.0 / np.einsum("kj,kj->k", bary[hit], 1.0 / all_depth[face[hit]])
    return masks, depth


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_both_backends_agree_with_each_other_and_with_the_projected_mesh(scene, renders):
    spec, geometries = scene
    masks, _ = projected_masks_and_depth(spec, geometries)
    b, m = renders["blender"].instance_ids, renders["mitsuba"].instance_ids
    assert set(np.unique(b)) <= {0, 1, 2, 3} and set(np.unique(m)) <= {0, 1, 2, 3}
    checked = 0
    for k, mask in masks.items():
        others = np.logical_or.reduce([masks[j] for j in masks if j != k])
        if (mask & others).any() or mask.sum() < 300:
            continue  # occluded or small: the criterion covers unoccluded instances of >= 300 px
        checked += 1
        assert iou(b == k, m == k) >= 0.97, k
        assert iou(b == k, mask) >= 0.97, k
        assert iou(m == k, mask) >= 0.97, k
    assert checked >= 2


def test_depth_matches_the_mesh_within_a_millimetre(scene, renders):
    spec, geometries = scene
    _, depth = projected_masks_and_depth(spec, geometries)
    for name, result in renders.items():
        both = (result.instance_ids > 0) & (depth > 0)
        err = np.abs(result.depth[both] - depth[both])
        assert np.median(err) < 1e-3, name
        assert np.all(result.depth[result.instance_ids == 0] == 0), name


def test_augmented_sample_keeps_the_projection_on_the_object(scene, registry):
    from synthgen.finish.produce import produce_sample
    from synthgen.scene.backgrounds import BackgroundLibrary
    from synthgen.scene.poses import object_geometry

    spec, _ = scene
    aug = AugmentSpec(shift_px=(9, -6), rotate_deg=12.0, contrast=1.1, exposure_stops=0.3)
    spec = SceneSpec(spec.camera, spec.objects[:2], spec.lights, spec.ambient, augmentation=aug, render=spec.render)
    geometries = {"die": object_geometry(registry, "die")}

    class InProcessOf:
        def __init__(self, name):
            self.name = name

        def render(self, s):
            return render_in_own_process(self.name, [s])[0]

    for name in ("blender", "mitsuba"):
        sample = produce_sample(spec, InProcessOf(name), BackgroundLibrary("builtin"), geometries)
        for ann in sample.annotations:
            rendered = sample.instance_ids == ann.instance_id
            assert iou(rendered, ann.mask) >= 0.97, (name, ann.instance_id)
        assert sample.image.shape == (H, W, 3) and sample.image.dtype == np.uint8


def _produce_samples(config, name: str, count: int):
    """`count` finished samples of shard 0 of `config`, rendered by backend `name` (run in a fresh process)."""
    from synthgen.finish.produce import produce_sample
    from synthgen.render.factory import make_renderer
    from synthgen.scene.sampler import SceneSampler

    sampler = SceneSampler(config)
    renderer = make_renderer(name)
    try:
        return [
            produce_sample(sampler.sample(0, i), renderer, sampler.backgrounds, sampler.poses.geometries)
            for i in range(count)
        ]
    finally:
        renderer.close()


def _produce_smoke(name: str, count: int):
    from pathlib import Path

    from synthgen.scene.config import load_scene_config

    config = load_scene_config(Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml")
    return _produce_samples(config, name, count)


@pytest.mark.parametrize("name", ["blender", "mitsuba"])
def test_smoke_scene_renders_for_real_with_exact_annotations(name):
    samples = run_in_fresh_process(_produce_smoke, name, 3, timeout=600)
    for sample in samples:
        assert sample.image.shape == (120, 160, 3) and sample.image.std() > 5
        assert sample.render_info["renderer"] == name
        for ann in sample.annotations:
            assert ann.in_view_fract >= 0.8
            if ann.px_count_visib >= 300 and ann.visib_fract > 0.99:
                assert iou(sample.instance_ids == ann.instance_id, ann.mask) >= 0.97
            assert 0.0 <= ann.visib_fract <= 1.0
        objects = sample.depth[sample.instance_ids > 0]
        assert objects.size and np.all((objects > 0.05) & (objects < 0.3))  # smoke dice sit at 8-20 cm


# --------------------------------------------------------------------------- overscan (issue 25)


def test_both_backends_render_a_window_camera_as_the_same_rays_and_colour_covers_the_ids(scene, renders):
    """Each backend honours a render window (synthgen.finish.composite.render_camera): its
    id map, on the pixels it shares with the frame render, is the frame render's; and
    after the warp the colour's coverage is the exact id map's, to the anti-aliased edge."""
    from synthgen.finish.composite import render_camera, warp_render

    spec, geometries = scene
    aug = AugmentSpec(shift_px=(25, -20), rotate_deg=12.0)
    camera, window = render_camera(spec.camera, aug)
    assert camera.width > W and camera.height > H
    x0, y0 = window[:2]
    meshes = [
        (o.instance_id, *geometries[o.class_name], True, o.R_array, o.t_array) for o in spec.objects
    ]  # the die and zebra meshes are closed volumes
    for name in ("blender", "mitsuba"):
        result = render_in_own_process(name, [SceneSpec(camera, spec.objects, spec.lights, spec.ambient,
                                                        render=spec.render)])[0]  # fmt: skip
        assert result.alpha.shape == (camera.height, camera.width), name
        # Frame pixels (u, v) are window pixels (u - x0, v - y0): compare where both exist.
        us, vs = slice(max(x0, 0), min(x0 + camera.width, W)), slice(max(y0, 0), min(y0 + camera.height, H))
        shared = result.instance_ids[vs.start - y0 : vs.stop - y0, us.start - x0 : us.stop - x0]
        frame = renders[name].instance_ids[vs, us]
        assert (shared != frame).sum() <= 3, name  # the same rays; a float tie may flip an edge pixel
        warped, _, _ = warp_render(result, spec.camera.K_array, aug, meshes=meshes, window=window)
        assert iou(warped.alpha > 0.5, warped.instance_ids > 0) >= 0.97, name
        assert all((warped.instance_ids == k).sum() > 300 for k in (1, 2)), name


OVERSCAN_W, OVERSCAN_H = 128, 96


def overscan_scene_config(rotate_deg: float):
    """Small images, a strong shift (and rotation), dice up to the frame's edges: an image
    cut at the render's border shows here in nearly every image."""
    from synthgen.scene.config import parse_scene_config

    return parse_scene_config(
        {
            "seed": 25,
            "camera": {"width": OVERSCAN_W, "height": OVERSCAN_H,
                       "K": [[160.0, 0.0, 63.5], [0.0, 160.0, 47.5], [0.0, 0.0, 1.0]]},
            "objects": {"classes": ["die"], "count": [1, 2]},
            "pose": {"z": [0.1, 0.16], "min_in_view": 0.8},
            "lighting": {"count": [1, 1]},
            "augmentation": {"shift_px": 24, "rotate_deg": rotate_deg},
            "render": {"preset": "fast", "samples": 2},
        },
        "overscan.yaml",
    )  # fmt: skip


def _produce_overscan(name: str, count: int, rotate_deg: float):
    return _produce_samples(overscan_scene_config(rotate_deg), name, count)


def unoccluded_instances_inside_the_frame(sample, geometry):
    """Annotations of the instances whose full silhouette (independent rasteriser, final K
    and pose) lies inside the image and meets no other instance's silhouette."""
    size = (sample.image.shape[1], sample.image.shape[0])
    silhouettes = {
        o.instance_id: silhouette(geometry.vertices, geometry.faces, o.R, o.t, sample.K, size, geometry.closed)
        for o in sample.objects
    }
    masks = {k: s.image_mask() for k, s in silhouettes.items()}
    for ann in sample.annotations:
        k = ann.instance_id
        if silhouettes[k].in_view_fract < 1.0 or silhouettes[k].px_count_all < 100:
            continue
        if any((masks[k] & masks[j]).any() for j in masks if j != k):
            continue
        yield ann


@pytest.mark.parametrize("rotate_deg", [20.0, 0.0], ids=["shift+rotation", "shift"])
@pytest.mark.parametrize("name", ["blender", "mitsuba"])
def test_no_unoccluded_instance_inside_the_frame_loses_visibility_to_the_shift_or_rotation(name, rotate_deg, registry):
    """Issue 25: the 2D augmentation cut objects at the edge of the render. An instance that
    nothing occludes and whose whole silhouette lies in the final frame is seen whole (the
    rotation's ids are rasterised in the final camera, the shift's are the renderer's)."""
    from synthgen.scene.poses import object_geometry

    geometry = object_geometry(registry, "die")
    samples = run_in_fresh_process(_produce_overscan, name, 8, rotate_deg, timeout=600)
    checked, near_edge, low = 0, 0, []
    for i, sample in enumerate(samples):
        aug = sample.spec.augmentation
        assert aug.shift_px != (0, 0) and (aug.rotate_deg != 0.0) == bool(rotate_deg), i  # it was drawn
        assert sample.image.shape == (OVERSCAN_H, OVERSCAN_W, 3)
        for ann in unoccluded_instances_inside_the_frame(sample, geometry):
            checked += 1
            x, y, w, h = ann.bbox_obj
            near_edge += min(x, y, OVERSCAN_W - x - w, OVERSCAN_H - y - h) < 24
            if ann.visib_fract < 0.99 or ann.px_count_valid != ann.px_count_all:
                low.append((i, ann.instance_id, round(ann.visib_fract, 3), ann.px_count_valid, ann.px_count_all))
    assert checked >= 4 and near_edge >= 2, (checked, near_edge)  # the test saw what it is about
    assert not low, low
