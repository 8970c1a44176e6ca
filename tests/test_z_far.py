"""pose.z_far: where `z: auto` ends for a scene of several classes.

per_class (the default, and what every dataset before the field was rendered with) gives
each class the depth at which its own diameter spans min_diameter_px; shared gives
every class Eq. 3.12's one d_zmax, the nearest of those depths, so small classes look
smaller than large ones. Bounds, sampled poses, the checker and the manifest agree.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest

from synthgen.inspect.checks.own_classes import ConfigClasses
from synthgen.inspect.checks.report import CheckReport
from synthgen.scene.config import ConfigError, config_from_record, config_hash, parse_scene_config, recorded_config
from synthgen.scene.poses import ScenePoseSampler

CLASSES = ["die", "tiger_parent"]  # 28 mm against 168 mm: far depths six times apart


def scene(z_far=None, **pose):
    pose = {"z": "auto", "min_diameter_px": 32, **pose}
    if z_far is not None:
        pose["z_far"] = z_far
    data = {
        "camera": {"preset": "kinect_v2_color_crop", "width": 320, "height": 240},
        "objects": {"classes": CLASSES, "count": [1, 2]},
        "pose": pose,
    }
    return parse_scene_config(data, "z_far.yaml")


def focal(config) -> float:
    K = config.camera.K_array
    return 0.5 * (K[0, 0] + K[1, 1])


def test_shared_far_depth_is_the_smallest_class_own_and_per_class_is_each_own(registry):
    own = ScenePoseSampler(scene(), registry)
    shared = ScenePoseSampler(scene("shared"), registry)
    f = focal(own.config)
    for name, geom in own.geometries.items():
        assert own.bounds[name].z[1] == pytest.approx(f * geom.diameter / 32)  # spans min_diameter_px there
        assert shared.bounds[name].z[0] == own.bounds[name].z[0]  # d_zmin stays the class's own
        assert shared.bounds[name].z[1] == pytest.approx(own.bounds["die"].z[1])
    # At the shared far depth the tiger still spans its true size ratio to the die: ~6x the pixels.
    tiger = shared.geometries["tiger_parent"].diameter
    assert f * tiger / shared.bounds["tiger_parent"].z[1] > 5 * 32


def test_sampled_poses_keep_every_class_within_the_shared_far_depth(registry):
    own = ScenePoseSampler(scene(), registry)
    shared = ScenePoseSampler(scene("shared"), registry)
    z_far = shared.bounds["die"].z[1]

    def tiger_depths(sampler):
        return [o.t[2] for i in range(40) for o in sampler.sample(0, i) if o.name == "tiger_parent"]

    assert max(tiger_depths(shared)) <= z_far + 1e-9
    assert max(tiger_depths(own)) > 2 * z_far  # the option matters: per class, the tiger goes much further


def test_a_shared_far_depth_nearer_than_a_class_can_fit_fails_naming_the_class_and_the_fixes(registry):
    own = ScenePoseSampler(scene(), registry)
    f, die = focal(own.config), own.geometries["die"].diameter
    # min_diameter_px whose die far depth lies before the tiger's d_zmin, though the die alone fits
    px = 1.5 * f * die / own.bounds["tiger_parent"].z[0]
    assert px < f * die / own.bounds["die"].z[0]
    ScenePoseSampler(scene(min_diameter_px=px), registry)  # per class: feasible
    with pytest.raises(ConfigError) as err:
        ScenePoseSampler(scene("shared", min_diameter_px=px), registry)
    message = str(err.value)
    assert message.startswith("z_far.yaml: pose.z_far: shared leaves no depth for 'tiger_parent'"), message
    assert "pose.z_far: per_class" in message and "smaller pose.min_diameter_px" in message


def test_z_far_is_refused_with_a_literal_z_and_must_be_a_known_word():
    with pytest.raises(ConfigError, match=r"z_far.yaml: pose.z_far: 'shared' \(expected no z_far when z is given"):
        scene("shared", z=[0.3, 0.9])
    with pytest.raises(ConfigError, match=r"pose.z_far: 'far' \(expected one of per_class, shared\)"):
        scene("far")


def test_the_default_is_recorded_and_hashed_as_before_the_field_existed_and_both_rebuild(registry):
    per_class, shared = scene(), scene("shared")
    assert per_class.pose.z_far == "per_class"
    old_form = dataclasses.asdict(per_class)
    del old_form["pose"]["z_far"]
    assert recorded_config(per_class) == old_form
    assert config_hash(per_class) == hashlib.sha256(json.dumps(old_form, sort_keys=True).encode()).hexdigest()
    assert recorded_config(shared)["pose"]["z_far"] == "shared"
    assert config_hash(shared) != config_hash(per_class)
    for config in (per_class, shared):
        assert config_from_record(json.loads(json.dumps(recorded_config(config)))) == config


def test_the_checker_bounds_each_class_as_the_sampler_did(registry, tmp_path):
    for config in (scene(), scene("shared")):
        sampler = ScenePoseSampler(config, registry)
        classes = ConfigClasses(config, CheckReport(path=tmp_path))
        for name in CLASSES:
            bounds, problem = classes.bounds(name)
            assert problem is None
            assert np.allclose(bounds.z, sampler.bounds[name].z)
