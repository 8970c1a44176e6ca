from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from synthgen.core.silhouette import silhouette
from synthgen.scene.config import ConfigError, load_scene_config, parse_scene_config
from synthgen.scene.sampler import SceneSampler, augmented_camera_and_poses, color_temperature_to_rgb

SCENES = Path(__file__).resolve().parents[1] / "scenes"


@pytest.fixture(scope="module")
def dice_sampler(registry):
    return SceneSampler(load_scene_config(SCENES / "dice.yaml"), registry)


def test_spec_is_a_pure_function_of_seed_shard_and_index(dice_sampler, registry):
    again = SceneSampler(load_scene_config(SCENES / "dice.yaml"), registry)
    for index in (0, 3, 7):
        assert dice_sampler.sample(2, index) == again.sample(2, index)
    assert dice_sampler.sample(2, 0) != dice_sampler.sample(2, 1)


def test_drawn_parameters_lie_in_the_configured_ranges(dice_sampler):
    cfg = dice_sampler.config
    for index in range(20):
        spec = dice_sampler.sample(0, index)
        assert cfg.objects.count[0] <= len(spec.objects) <= cfg.objects.count[1]
        assert [o.instance_id for o in spec.objects] == list(range(1, len(spec.objects) + 1))
        assert cfg.lighting.count[0] <= len(spec.lights) <= cfg.lighting.count[1]
        centroid = np.mean([o.t for o in spec.objects], axis=0)
        for light in spec.lights:
            d = np.linalg.norm(np.array(light.position) - centroid)
            assert cfg.lighting.distance_m[0] - 1e-9 <= d <= cfg.lighting.distance_m[1] + 1e-9
            assert cfg.lighting.intensity_w[0] <= light.power_w <= cfg.lighting.intensity_w[1]
            # on the camera's side of the objects (a hemisphere facing the camera)
            assert np.dot(np.array(light.position) - centroid, -centroid) > 0
        for o in spec.objects:
            m = o.material
            assert abs(m.hue_shift) <= cfg.materials.hue_jitter
            assert cfg.materials.roughness[0] <= m.roughness <= cfg.materials.roughness[1]
        K = spec.camera.K_array
        nominal = cfg.camera.K_array
        assert abs(K[0, 0] / nominal[0, 0] - 1) <= cfg.camera.focal_jitter + 1e-12
        assert np.all(np.abs(K[:2, 2] - nominal[:2, 2]) <= cfg.camera.principal_jitter_px + 1e-12)
        a = spec.augmentation
        assert max(abs(a.shift_px[0]), abs(a.shift_px[1])) <= cfg.augmentation.shift_px
        assert abs(a.rotate_deg) <= cfg.augmentation.rotate_deg
        assert not a.flip  # dice are not mirror-symmetric
        assert spec.render.samples == 8 and spec.render.preset == "fast"


def test_augmented_poses_still_meet_min_in_view(dice_sampler):
    cfg = dice_sampler.config
    for index in range(40):
        spec = dice_sampler.sample(1, index)
        K, poses = augmented_camera_and_poses(
            spec.camera.K_array, [(o.R_array, o.t_array) for o in spec.objects], spec.augmentation
        )
        for o, (R, t) in zip(spec.objects, poses, strict=True):
            g = dice_sampler.poses.geometries[o.class_name]
            sil = silhouette(g.vertices, g.faces, R, t, K, (cfg.camera.width, cfg.camera.height))
            assert sil.in_view_fract >= cfg.pose.min_in_view


def test_in_plane_rotation_keeps_depth_and_moves_the_projection_by_the_homography():
    K = np.array([[500.0, 0, 300.0], [0, 450.0, 200.0], [0, 0, 1]])
    from synthgen.scene.spec import AugmentSpec

    R, t = np.eye(3), np.array([0.05, -0.02, 0.7])
    K2, [(_, t2)] = augmented_camera_and_poses(K, [(R, t)], AugmentSpec(rotate_deg=30.0, shift_px=(3, -2)))
    assert t2[2] == pytest.approx(t[2])
    a = np.radians(30.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    H = K @ Rz @ np.linalg.inv(K)
    p = H @ (K @ t)
    expected = p[:2] / p[2] + [3, -2]
    q = K2 @ t2
    assert np.allclose(q[:2] / q[2], expected)


def test_a_flip_in_a_config_built_in_code_is_refused_not_dropped(dice_sampler, registry):
    import dataclasses

    cfg = dice_sampler.config
    flipped = dataclasses.replace(cfg, augmentation=dataclasses.replace(cfg.augmentation, flip=True))
    with pytest.raises(ConfigError, match=r"dice.yaml: augmentation.flip: True \(expected False"):
        SceneSampler(flipped, registry)
    from synthgen.scene.spec import AugmentSpec

    with pytest.raises(ValueError, match="flip"):
        augmented_camera_and_poses(np.eye(3), [], AugmentSpec(flip=True))


def test_colour_temperature_runs_from_warm_to_cool():
    warm, white, cool = (color_temperature_to_rgb(k) for k in (2700, 6600, 12000))
    assert warm[0] == 1.0 and warm[2] < 0.3
    assert min(white) > 0.85
    assert cool[2] == 1.0 and cool[0] < 0.8


def test_toy_scene_draws_distinct_toys_per_image(registry):
    cfg = parse_scene_config(
        {
            "camera": {"preset": "kinect_v2_color_crop"},
            "objects": {"classes": ["zebra_parent", "lion_child", "rhino_parent"], "count": [3, 3]},
            "pose": {"z": [0.5, 1.0]},
        },
        "toys.yaml",
    )
    spec = SceneSampler(cfg, registry).sample(0, 0)
    assert sorted(o.class_name for o in spec.objects) == ["lion_child", "rhino_parent", "zebra_parent"]
    assert {o.class_id for o in spec.objects} == {registry.get(n).class_id for n in cfg.objects.classes}
