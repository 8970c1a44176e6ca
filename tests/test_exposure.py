"""The exposure model (synthgen.finish.exposure): metering, gain, its draw, its config, its measure.

Hand-made RenderResults with known linear values check the formula; one real Blender
render (64x48) checks that the exposure changes pixels and nothing else.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from synthgen.core.colour import linear_to_srgb_u8, srgb_to_linear
from synthgen.finish.composite import composite
from synthgen.finish.exposure import (
    Metering,
    expose_render,
    exposure_gain,
    highlight_shoulder,
    meter_objects,
    object_brightness,
)
from synthgen.inspect.stats import brightness_summary
from synthgen.scene.config import ConfigError, ExposureConfig, load_scene_config, parse_scene_config
from synthgen.scene.sampler import SceneSampler
from synthgen.scene.spec import ExposureSpec, RenderResult

SCENES = Path(__file__).resolve().parents[1] / "scenes"
AUTO = ExposureSpec(mode="auto", target_brightness=128.0, offset_stops=0.0, highlight_percentile=None)


def _flat_render(values: dict[int, float], size=(40, 30)) -> RenderResult:
    """Instance k fills columns [10 k, 10 k + 10) of rows 5..24 with grey linear values[k]
    (alpha 1); the rest is background (black, alpha 0)."""
    w, h = size
    rgb = np.zeros((h, w, 3), np.float32)
    alpha = np.zeros((h, w), np.float32)
    ids = np.zeros((h, w), np.uint16)
    for k, v in values.items():
        rgb[5:25, 10 * k : 10 * k + 10] = v
        alpha[5:25, 10 * k : 10 * k + 10] = 1.0
        ids[5:25, 10 * k : 10 * k + 10] = k
    return RenderResult(rgb, alpha, ids, np.where(ids > 0, 0.5, 0.0).astype(np.float32), "test")


def _target(code_value: float) -> float:
    return float(srgb_to_linear(np.float32(code_value / 255.0)))


# ----------------------------------------------------------------------------- metering and gain


def test_a_flat_object_is_scaled_onto_the_target_exactly():
    result = _flat_render({1: 0.8})
    exposed, info = expose_render(result, AUTO)
    assert info["metered_median"] == pytest.approx(0.8, rel=1e-6)
    assert info["gain"] == pytest.approx(_target(128) / 0.8, rel=1e-6)
    np.testing.assert_allclose(exposed.rgb[5:25, 10:20], _target(128), rtol=1e-6)
    assert (exposed.rgb[ids0 := result.instance_ids == 0] == 0).all() and ids0.any()
    # and the stored 8-bit value is the target code value
    image = linear_to_srgb_u8(composite(exposed.rgb, exposed.alpha, np.zeros((30, 40, 3), np.uint8)))
    assert object_brightness(image, result.instance_ids == 1) == (128.0, 0.0)


@pytest.mark.parametrize("offset", [-0.5, 0.25, 1.0])
def test_the_offset_scales_the_target_by_two_to_the_offset(offset):
    exposed, info = expose_render(_flat_render({1: 0.8}), replace(AUTO, offset_stops=offset))
    np.testing.assert_allclose(exposed.rgb[10, 12], _target(128) * 2.0**offset, rtol=1e-6)
    assert info["gain"] == pytest.approx(_target(128) / 0.8 * 2.0**offset, rel=1e-6)


def test_premultiplied_edges_are_metered_unpremultiplied_and_scaled_alike():
    result = _flat_render({1: 0.4})
    result.alpha[5:25, 19] = 0.6  # an edge column: coverage 0.6, colour 0.4 -> premultiplied 0.24
    result.rgb[5:25, 19] = 0.4 * 0.6
    exposed, info = expose_render(result, AUTO)
    assert info["metered_median"] == pytest.approx(0.4, rel=1e-6)  # not pulled down by the edge
    np.testing.assert_allclose(exposed.rgb[10, 19] / exposed.alpha[10, 19], _target(128), rtol=1e-6)


def test_each_instance_counts_once_in_the_meter():
    # instance 1 (dark, 200 px) and instances 2, 3 (bright, 200 px each): the median of
    # the three instance medians is the bright value whatever the pixel counts; a pixel
    # median would be the same here, so make the dark one bigger
    result = _flat_render({1: 0.1, 2: 0.5, 3: 0.6}, size=(40, 30))
    result.rgb[:, :10] = 0.1  # instance 1 now covers columns 0-9 of every row: 300 px
    result.alpha[:, :10] = 1.0
    result.instance_ids[:, :10] = 1
    metering = meter_objects(result.rgb, result.alpha, result.instance_ids)
    assert metering.instances == 3
    assert metering.median == pytest.approx(0.5)  # median of (0.1, 0.5, 0.6)


def test_highlights_lower_the_gain_but_by_at_most_highlight_max_stops():
    result = _flat_render({1: 0.1})
    result.rgb[5:9, 10:20] = 2.0  # 40 of 200 pixels (20 %) a glint 20x the body
    spec = replace(AUTO, highlight_percentile=90.0, highlight_level=240.0, highlight_max_stops=10.0)
    _, info = expose_render(result, spec)
    assert info["metered_highlight"] == pytest.approx(2.0)
    assert info["gain"] == pytest.approx(_target(240) / 2.0, rel=1e-6) and info["highlight_limited"]
    _, bounded = expose_render(result, replace(spec, highlight_max_stops=1.0))
    assert bounded["gain"] == pytest.approx(_target(128) / 0.1 / 2.0, rel=1e-6)
    # a render whose highlights fit below the level is exposed for the target alone
    _, calm = expose_render(_flat_render({1: 0.1}), spec)
    assert calm["gain"] == pytest.approx(_target(128) / 0.1, rel=1e-6) and not calm["highlight_limited"]


def test_mode_off_returns_the_render_itself():
    result = _flat_render({1: 0.8})
    exposed, info = expose_render(result, ExposureSpec(mode="off"))
    assert exposed is result and info["gain"] == 1.0


def test_nothing_to_meter_leaves_the_offset_alone():
    assert exposure_gain(Metering(None, None, 0), replace(AUTO, offset_stops=0.5)) == pytest.approx(2**0.5)
    with pytest.raises(ValueError, match=r"exposure\.mode"):
        exposure_gain(Metering(None, None, 0), ExposureSpec(mode="bright"))


def test_shoulder_is_the_identity_below_the_knee_and_stays_below_one():
    x = np.array([0.0, 0.3, 0.7, 0.71, 1.0, 4.0, 100.0], np.float32)
    y = highlight_shoulder(x, 0.7)
    np.testing.assert_array_equal(y[:3], x[:3])
    assert (np.diff(y[:-1]) > 0).all() and y[:-1].max() < 1.0
    assert y[-1] <= 1.0  # float32 rounds 1 - e^-330 to 1: never above
    slope = (highlight_shoulder(np.float32([0.7001]), 0.7) - 0.7) / 1e-4
    assert slope == pytest.approx(1.0, abs=1e-2)  # continuous slope at the knee


# ----------------------------------------------------------------------------- the measure


def test_object_brightness_is_the_median_max_channel_and_the_clipped_share():
    image = np.zeros((4, 5, 3), np.uint8)
    image[0, :, 0] = [10, 20, 30, 250, 255]  # red channel is the max
    image[1, :, 2] = [100, 249, 251, 0, 0]  # blue channel is the max
    mask = np.zeros((4, 5), bool)
    mask[0, :] = True
    mask[1, :3] = True  # 8 pixels: max-channel 10, 20, 30, 250, 255, 100, 249, 251
    median, clipped = object_brightness(image, mask)
    assert median == (100 + 249) / 2  # sorted: 10 20 30 100 | 249 250 251 255
    assert clipped == 3 / 8  # 250, 251, 255
    assert all(np.isnan(object_brightness(image, np.zeros((4, 5), bool))))


def test_brightness_summary_is_the_median_and_the_90th_percentile():
    # 11 measured instances and one without visible pixels (NaN, NaN)
    median = np.array([100.0, 140.0, *[120.0] * 9, np.nan])
    clipped = np.array([*(np.arange(11) / 100.0), np.nan])  # 0, 0.01, ..., 0.10
    summary = brightness_summary(median, clipped)
    assert summary["brightness_median"] == 120.0
    assert summary["clipped_share_p90"] == pytest.approx(0.09)  # the 10th of 11 sorted values
    assert summary["instances_measured"] == 11


# ----------------------------------------------------------------------------- config and draw


def test_scenes_expose_automatically_by_default():
    cfg = parse_scene_config({"camera": {"preset": "primesense_lm"}, "objects": {"classes": ["die"]}}, "s.yaml")
    assert cfg.exposure == ExposureConfig() and cfg.exposure.mode == "auto"


@pytest.mark.parametrize(
    "section, field, match",
    [
        ({"mode": "bright"}, "mode", "one of auto, off"),
        ({"target_brightness": 300}, "target_brightness", r"\[1.0, 254.0\]"),
        ({"offset_stops": [0.5, -0.5]}, "offset_stops", "min 0.5 > max -0.5"),
        ({"offset_stops": [-9, 0]}, "offset_stops", r"\[-4.0, 4.0\]"),
        ({"shoulder_knee": 1.5}, "shoulder_knee", "or null for a hard clip"),
        ({"highlight_percentile": 20}, "highlight_percentile", r"\[50, 100\]"),
        ({"target_brightness": 200, "highlight_level": 150}, "highlight_level", "highlight_level >= target"),
        ({"highlight_max_stops": -1}, "highlight_max_stops", r"\[0.0, 10.0\]"),
        ({"target": 120}, "target", "unknown key"),
    ],
)
def test_bad_exposure_sections_name_file_field_and_fix(section, field, match):
    data = {"camera": {"preset": "primesense_lm"}, "objects": {"classes": ["die"]}, "exposure": section}
    with pytest.raises(ConfigError, match=rf"^scenes/x\.yaml: exposure\.{field}: .*{match}"):
        parse_scene_config(data, "scenes/x.yaml")


@pytest.fixture(scope="module")
def smoke_config():
    return load_scene_config(SCENES / "smoke.yaml")


def test_the_offset_is_drawn_per_image_within_range_and_reproducibly(smoke_config, registry):
    cfg = replace(smoke_config, exposure=replace(smoke_config.exposure, offset_stops=(-0.7, 0.3)))
    sampler, again = SceneSampler(cfg, registry), SceneSampler(cfg, registry)
    offsets = [sampler.sample(0, i).exposure.offset_stops for i in range(12)]
    assert all(-0.7 <= o <= 0.3 for o in offsets)
    assert len(set(offsets)) == len(offsets)  # a new draw per image
    assert offsets == [again.sample(0, i).exposure.offset_stops for i in range(12)]
    spec = sampler.sample(0, 3)
    assert spec.exposure == ExposureSpec("auto", 128.0, offsets[3], 98.0, 240.0, 1.0, None)


def test_the_exposure_draw_shifts_no_other_draw(smoke_config, registry):
    off = replace(smoke_config, exposure=replace(smoke_config.exposure, mode="off"))
    on, without = SceneSampler(smoke_config, registry), SceneSampler(off, registry)
    for index in range(5):
        a, b = on.sample(1, index), without.sample(1, index)
        assert a.exposure.mode == "auto" and b.exposure.mode == "off"
        assert replace(a, exposure=b.exposure) == b


def test_a_manifest_from_before_the_exposure_model_rebuilds_with_exposure_off(smoke_config):
    from synthgen.inspect.checks.manifest import rebuilt_config_hash
    from synthgen.scene.config import config_from_record, config_hash, recorded_config

    recorded = json.loads(json.dumps(recorded_config(smoke_config)))  # as a manifest records it
    assert config_hash(config_from_record(recorded)) == config_hash(smoke_config)
    del recorded["exposure"]
    legacy = config_from_record(recorded)
    assert legacy.exposure.mode == "off"
    import hashlib

    raw = hashlib.sha256(json.dumps(recorded, sort_keys=True).encode()).hexdigest()
    assert rebuilt_config_hash(legacy, recorded) == raw


# ----------------------------------------------------------------------------- a real render


@pytest.mark.slow
def test_exposure_changes_the_pixels_and_no_annotation(registry):
    from synthgen.dataset.shards import sample_members
    from synthgen.finish.produce import produce_sample
    from synthgen.render.blender import BlenderRenderer

    cfg = parse_scene_config(
        {
            "seed": 7,
            "camera": {"width": 64, "height": 48, "K": [[80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 1.0]]},
            "objects": {"classes": ["die"], "count": [2, 2]},
            "pose": {"z": [0.06, 0.12]},
            "augmentation": {"shift_px": 4, "rotate_deg": 10},
            "render": {"samples": 4},
        },
        "tiny.yaml",
    )
    sampler = SceneSampler(cfg, registry)
    spec = sampler.sample(0, 1)
    assert spec.exposure.mode == "auto" and spec.augmentation.rotate_deg != 0
    renderer = BlenderRenderer()
    try:
        on = produce_sample(spec, renderer, sampler.backgrounds, sampler.poses.geometries)
        off = produce_sample(
            replace(spec, exposure=ExposureSpec(mode="off")), renderer, sampler.backgrounds, sampler.poses.geometries
        )
    finally:
        renderer.close()
    members_on = sample_members("k", on, "png", 95, True)
    members_off = sample_members("k", off, "png", 95, True)
    for member in ("k.gt.json", "k.gt_info.json", "k.mask.json", "k.mask_visib.json", "k.camera.json", "k.depth.png"):
        assert members_on[member] == members_off[member], member
    np.testing.assert_array_equal(on.depth, off.depth)
    np.testing.assert_array_equal(on.instance_ids, off.instance_ids)
    assert members_on["k.rgb.png"] != members_off["k.rgb.png"]
    objects = on.instance_ids > 0
    assert np.abs(on.image[objects].astype(int) - off.image[objects]).mean() > 2  # the objects changed
    import cv2

    near_objects = cv2.dilate(objects.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    np.testing.assert_array_equal(on.image[~near_objects], off.image[~near_objects])  # the photo is not exposed
    exposure = on.render_info["exposure"]
    assert exposure["mode"] == "auto" and exposure["gain"] != 1.0 and exposure["metered_median"] > 0
    assert off.render_info["exposure"]["gain"] == 1.0
    recorded = json.loads(members_on["k.synthgen.json"])
    assert recorded["spec"]["exposure"]["offset_stops"] == spec.exposure.offset_stops
    assert recorded["render"]["exposure"]["gain"] == exposure["gain"]
