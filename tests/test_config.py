from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from synthgen.scene.config import CAMERA_PRESETS, ConfigError, load_scene_config

SCENES = Path(__file__).resolve().parents[1] / "scenes"

BASE = {
    "camera": {"width": 160, "height": 120, "K": [[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]]},
    "objects": {"classes": ["die"], "count": [1, 2]},
}


def write_scene(tmp_path: Path, data: dict, name: str = "scene.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def with_change(section: str, key: str, value) -> dict:
    data = yaml.safe_load(yaml.safe_dump(BASE))
    data.setdefault(section, {})[key] = value
    return data


@pytest.mark.parametrize("name", ["dice", "animal_toys", "smoke"])
def test_shipped_scenes_load(name):
    cfg = load_scene_config(SCENES / f"{name}.yaml")
    assert cfg.name == name
    assert cfg.objects.classes
    assert cfg.camera.K_array.shape == (3, 3)


def test_config_is_frozen(tmp_path):
    cfg = load_scene_config(write_scene(tmp_path, BASE))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.pose.min_in_view = 0.1  # type: ignore[misc]


def test_camera_preset_gives_the_kinect_crop_intrinsics(tmp_path):
    data = dict(BASE, camera={"preset": "kinect_v2_color_crop"})
    cfg = load_scene_config(write_scene(tmp_path, data))
    width, height, (fx, fy, cx, cy) = CAMERA_PRESETS["kinect_v2_color_crop"]
    assert (cfg.camera.width, cfg.camera.height) == (width, height) == (640, 480)
    assert cfg.camera.K[0] == (fx, 0.0, cx) and cfg.camera.K[1] == (0.0, fy, cy)


def test_resized_preset_keeps_the_field_of_view(tmp_path):
    data = dict(BASE, camera={"preset": "kinect_v2_color", "width": 960, "height": 540})
    cfg = load_scene_config(write_scene(tmp_path, data))
    assert cfg.camera.K[0][0] == pytest.approx(1081.3720703125 / 2)
    assert cfg.camera.K[0][2] == pytest.approx(479.5)  # pixel centres scale about -0.5


@pytest.mark.parametrize(
    ("section", "key", "value", "expected"),
    [
        ("pose", "z", [0.9, 0.3], "pose.z: [0.9, 0.3]: min 0.9 > max 0.3 (expected [min, max]"),
        ("pose", "mode", "sphere", "pose.mode: 'sphere' (expected one of frustum, box)"),
        ("pose", "min_in_view", 1.5, "pose.min_in_view: 1.5 (expected a number in [0.0, 1.0])"),
        ("pose", "zz", 1, "pose.zz: unknown key"),
        ("objects", "classes", ["unicorn"], "objects.classes: 'unicorn' (expected a known class: die"),
        ("objects", "count", [3, 1], "objects.count: [3, 1]: min 3 > max 1"),
        ("camera", "K", [[1, 2], [3, 4]], "camera.K: [[1, 2], [3, 4]] (expected [[fx, 0, cx]"),
        ("camera", "preset", "gopro", "camera.preset: 'gopro' (expected one of kinect_v2_color"),
        ("lighting", "intensity_w", [-1, 5], "lighting.intensity_w: [-1, 5] (expected [min, max], numbers >= 0.0"),
        ("output", "splits", {"train": 0.5, "val": 0.2}, "output.splits"),
        ("output", "image_format", "bmp", "output.image_format: 'bmp' (expected one of jpg, png)"),
        ("background", "source", "/no/such/folder", "background.source: '/no/such/folder'"),
        ("render", "renderer", "povray", "render.renderer: 'povray' (expected one of blender, mitsuba)"),
    ],
)
def test_bad_fields_name_file_field_value_and_expected_form(tmp_path, section, key, value, expected):
    path = write_scene(tmp_path, with_change(section, key, value))
    with pytest.raises(ConfigError) as err:
        load_scene_config(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ")
    assert expected in message


def test_unknown_top_level_key_is_an_error(tmp_path):
    path = write_scene(tmp_path, dict(BASE, lightning={"count": [1, 2]}))
    with pytest.raises(ConfigError, match=r"lightning: unknown key \(expected one of: .*lighting"):
        load_scene_config(path)


def test_box_mode_needs_literal_bounds(tmp_path):
    path = write_scene(tmp_path, with_change("pose", "mode", "box"))
    with pytest.raises(ConfigError, match=r"pose.z: missing \(box mode takes literal bounds"):
        load_scene_config(path)


def test_frustum_mode_refuses_literal_lateral_bounds(tmp_path):
    path = write_scene(tmp_path, with_change("pose", "x", [-0.1, 0.1]))
    with pytest.raises(ConfigError, match=r"pose.x: .*no x/y in frustum mode"):
        load_scene_config(path)


def test_missing_camera_and_missing_file_are_named(tmp_path):
    path = write_scene(tmp_path, {"objects": BASE["objects"]})
    with pytest.raises(ConfigError, match=r"camera: missing"):
        load_scene_config(path)
    with pytest.raises(ConfigError, match=r"no such scene file"):
        load_scene_config(tmp_path / "nope.yaml")


def test_invalid_yaml_is_reported_with_the_file(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("camera: [unclosed\n")
    with pytest.raises(ConfigError, match=r"broken.yaml: not valid YAML"):
        load_scene_config(path)


def test_augmentation_flip_true_is_refused_naming_file_and_field_and_false_still_loads(tmp_path):
    path = write_scene(tmp_path, with_change("augmentation", "flip", True))
    with pytest.raises(ConfigError) as err:
        load_scene_config(path)
    message = str(err.value)
    assert message.startswith(f"{path}: augmentation.flip: true is not supported (expected false")
    assert "mirror plane" in message
    load_scene_config(write_scene(tmp_path, with_change("augmentation", "flip", False)))  # false still loads
    with pytest.raises(ConfigError, match=r"augmentation.flip: 'yes' \(expected true or false\)"):
        load_scene_config(write_scene(tmp_path, with_change("augmentation", "flip", "yes")))
