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


def _produce_smoke(name: str, count: int):
    from pathlib import Path

    from synthgen.finish.produce import produce_sample
    from synthgen.render.factory import make_renderer
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.sampler import SceneSampler

    config = load_scene_config(Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml")
    sampler = SceneSampler(config)
    renderer = make_renderer(name)
    try:
        return [
            produce_sample(sampler.sample(0, i), renderer, sampler.backgrounds, sampler.poses.geometries)
            for i in range(count)
        ]
    finally:
        renderer.close()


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
