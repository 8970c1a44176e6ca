"""An unoccluded object wholly in view is fully visible: visib_fract 1 and px_count_valid ==
px_count_all, as in BOP (where both masks come from one renderer), also after the pose-exact
in-plane rotation, whose nearest-neighbour id warp used to lose about 1 % of the silhouette
along its edges. The fast tests use "perfect renders" (ids and depth from the numpy z-buffer);
the slow ones render the smoke scene with both backends, one renderer per process."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from synthgen.core.geometry import project_points, transform_points
from synthgen.core.raster import zbuffer
from synthgen.finish.annotate import annotate_instances
from synthgen.finish.composite import MIRROR_XZ, warp_pose, warp_render
from synthgen.render.factory import run_in_fresh_process
from synthgen.scene.spec import AugmentSpec, RenderResult

W, H = 200, 150
K_ANISO = np.array([[210.0, 0.0, 97.3], [0.0, 196.0, 77.8], [0.0, 0.0, 1.0]])  # fx != fy, off-centre


def rotation(axis, deg) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


@pytest.fixture(scope="module")
def die(registry):
    import trimesh

    v, f = registry.mesh("die").welded()
    assert trimesh.Trimesh(v, f, process=False).is_watertight
    return v, f


@pytest.fixture(scope="module")
def box():
    """A 3 x 2 x 1.5 cm box: closed, and symmetric in its x-z plane (for the flip)."""
    import trimesh

    mesh = trimesh.creation.box((0.03, 0.02, 0.015))
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)


def perfect_render(objects, K, size=(W, H)) -> RenderResult:
    """ids and z at every pixel centre from the numpy z-buffer (what an exact renderer gives);
    objects: (instance_id, vertices, faces, R, t)."""
    tris, zs, owner = [], [], []
    for instance_id, v, f, R, t in objects:
        cam = transform_points(v, R, t)
        tris.append(project_points(cam, K)[f])
        zs.append(cam[f][..., 2])
        owner.append(np.full(len(f), instance_id))
    z_all = np.concatenate(zs)
    face, bary = zbuffer(np.concatenate(tris), z_all, (size[1], size[0]))
    hit = face >= 0
    ids = np.zeros(face.shape, np.uint16)
    ids[hit] = np.concatenate(owner)[face[hit]]
    depth = np.zeros(face.shape, np.float32)
    depth[hit] = 1.0 / np.einsum("kj,kj->k", bary[hit], 1.0 / z_all[face[hit]])
    alpha = hit.astype(np.float32)
    return RenderResult(np.repeat(alpha[..., None], 3, 2), alpha, ids, depth, "perfect", {})


def warp_and_annotate(objects, K, aug, with_meshes=True, flip_plane=None):
    """warp_render (with or without meshes) then annotate_instances in the final camera."""
    result = perfect_render(objects, K)
    meshes = [(i, v, f, True, R, t) for i, v, f, R, t in objects] if with_meshes else None
    warped, K_new, Rz = warp_render(result, K, aug, mirror_symmetric=aug.flip, meshes=meshes)
    final = []
    for i, v, f, R, t in objects:
        R2, t2 = warp_pose(R, t, Rz, flip=aug.flip, S=flip_plane)
        final.append((i, v, f, True, R2, t2))
    return warped, K_new, annotate_instances(warped.instance_ids, warped.depth, final, K_new), final


ANGLES = [-14.7, 3.4, 9.3, 33.0, -120.0]


@pytest.mark.parametrize("angle", ANGLES)
def test_a_rotated_die_alone_in_view_is_fully_visible_with_valid_depth(die, angle):
    v, f = die
    objects = [(1, v, f, rotation([1, 2, 0.5], 40), np.array([0.004, -0.003, 0.16]))]
    warped, K_new, (ann,), final = warp_and_annotate(objects, K_ANISO, AugmentSpec(rotate_deg=angle, shift_px=(5, -3)))
    assert ann.in_view_fract == 1.0 and ann.px_count_all > 400
    assert ann.visib_fract == 1.0
    assert ann.px_count_valid == ann.px_count_all == ann.px_count_visib
    assert np.array_equal(warped.instance_ids == 1, ann.mask)
    # Depth is the rotated mesh's own z at each pixel centre (z is unchanged by the rotation).
    _, _, _, _, R2, t2 = final[0]
    expected = perfect_render([(1, v, f, R2, t2)], K_new).depth
    np.testing.assert_allclose(warped.depth, expected, atol=1e-9)


@pytest.mark.parametrize("angle", [-14.7, 9.3, 33.0])
def test_nearest_neighbour_id_warp_loses_edge_pixels(die, angle):
    """The old path (no meshes) on the same scene: the measured cause of visib_fract ~0.99."""
    v, f = die
    objects = [(1, v, f, rotation([1, 2, 0.5], 40), np.array([0.004, -0.003, 0.16]))]
    _, _, (ann,), _ = warp_and_annotate(objects, K_ANISO, AugmentSpec(rotate_deg=angle), with_meshes=False)
    assert ann.in_view_fract == 1.0
    assert ann.visib_fract < 0.998 and ann.px_count_valid < ann.px_count_all


def test_without_rotation_the_render_ids_are_kept_untouched(die):
    v, f = die
    objects = [(1, v, f, rotation([0, 1, 1], 70), np.array([-0.01, 0.005, 0.15]))]
    result = perfect_render(objects, K_ANISO)
    ids = result.instance_ids.copy()
    ids[0, 0] = 7  # a marker the mesh cannot produce: the shift moves the render's own array
    marked = replace(result, instance_ids=ids)
    meshes = [(1, v, f, True, *objects[0][3:])]
    warped, _, _ = warp_render(marked, K_ANISO, AugmentSpec(shift_px=(4, 2)), meshes=meshes)
    assert warped.instance_ids[2, 4] == 7
    assert np.array_equal(warped.instance_ids[2:, 4:], ids[:-2, :-4])


@pytest.mark.parametrize("angle", [12.0, -40.0])
def test_occluder_is_fully_visible_and_the_occluded_die_loses_only_the_covered_pixels(die, angle):
    v, f = die
    objects = [
        (1, v, f, rotation([1, 0, 1], 25), np.array([0.0, 0.0, 0.17])),  # behind
        (2, v, f, rotation([0, 1, 0.3], 60), np.array([0.006, 0.004, 0.14])),  # in front, overlapping
    ]
    warped, _, (back, front), _ = warp_and_annotate(objects, K_ANISO, AugmentSpec(rotate_deg=angle))
    assert (back.mask & front.mask).sum() > 100, "test scene: the dice must overlap"
    assert front.visib_fract == 1.0 and front.px_count_valid == front.px_count_all
    assert back.px_count_visib == (back.mask & ~front.mask).sum() < back.px_count_all
    assert not (back.mask_visib & front.mask_visib).any()
    assert back.px_count_valid == back.px_count_all  # the back die's pixels hold the front one's depth
    assert np.array_equal(warped.instance_ids > 0, back.mask | front.mask)


def test_pixels_the_render_never_saw_stay_empty(die):
    """A rotation brings image corners in from outside a render of the unaugmented frame
    alone: no id or depth there, even where the mesh projects (the image shows nothing of
    the object there). produce_sample renders a window that covers them (test_composite)."""
    v, f = die
    objects = [(1, v, f, np.eye(3), np.array([0.0412, -0.0595, 0.15]))]  # across the top edge, right
    warped, _, (ann,), _ = warp_and_annotate(objects, K_ANISO, AugmentSpec(rotate_deg=30.0))
    missing = ann.mask & (warped.instance_ids == 0)
    assert missing.sum() > 20, "test scene: part of the rotated die must come from outside the render"
    assert np.all(warped.depth[missing] == 0)
    assert ann.px_count_valid == ann.px_count_visib < ann.px_count_all


def test_flip_and_rotation_keep_a_mirror_symmetric_box_fully_visible(box):
    v, f = box
    objects = [(1, v, f, rotation([1, 1, 0.2], 35), np.array([0.01, -0.005, 0.15]))]
    aug = AugmentSpec(rotate_deg=21.0, shift_px=(-3, 2), flip=True)
    warped, K_new, (ann,), final = warp_and_annotate(objects, K_ANISO, aug, flip_plane=MIRROR_XZ)
    assert ann.in_view_fract == 1.0 and ann.px_count_all > 400
    assert ann.visib_fract == 1.0 and ann.px_count_valid == ann.px_count_all
    # The front surface's z (a culling slip under the mirror would give the back faces' z).
    _, _, _, _, R2, t2 = final[0]
    np.testing.assert_allclose(warped.depth, perfect_render([(1, v, f, R2, t2)], K_new).depth, atol=1e-9)


# ----------------------------------------------------------------------- real renders


SMOKE_AUGMENTATIONS = (AugmentSpec(), AugmentSpec(rotate_deg=-13.4, shift_px=(3, -2)), AugmentSpec(rotate_deg=9.3))


def _produce_smoke(name: str, count: int):
    """Smoke-scene samples 0..count-1 of shard 0, each with every SMOKE_AUGMENTATIONS entry."""
    from pathlib import Path

    from synthgen.finish.produce import produce_sample
    from synthgen.render.factory import make_renderer
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.sampler import SceneSampler

    config = load_scene_config(Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml")
    sampler = SceneSampler(config)
    renderer = make_renderer(name)
    try:
        out = []
        for i in range(count):
            spec = sampler.sample(0, i)
            for aug in SMOKE_AUGMENTATIONS:
                s = replace(spec, augmentation=aug)
                out.append(produce_sample(s, renderer, sampler.backgrounds, sampler.poses.geometries))
        return out
    finally:
        renderer.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["blender", "mitsuba"])
def test_unoccluded_instances_wholly_in_view_are_fully_visible_in_real_renders(name):
    samples = run_in_fresh_process(_produce_smoke, name, 6, timeout=900)
    checked = 0
    for sample in samples:
        masks = {a.instance_id: a.mask for a in sample.annotations}
        for ann in sample.annotations:
            # Wholly in the final frame suffices: the render covers the augmented image's
            # preimage (synthgen.finish.composite.render_camera), wherever the unaugmented
            # frame would have cut the object.
            others = [m for k, m in masks.items() if k != ann.instance_id]
            occluded = any((ann.mask & m).any() for m in others)
            if occluded or ann.in_view_fract < 1.0:
                continue
            checked += 1
            where = (name, sample.spec.seed_path, sample.spec.augmentation.rotate_deg, ann.instance_id)
            assert ann.visib_fract >= 0.998, where
            assert ann.px_count_valid == ann.px_count_all, where
    assert checked >= 8, f"{name}: only {checked} unoccluded instances wholly in view"
