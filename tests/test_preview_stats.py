"""synthgen.inspect.preview and synthgen.inspect.stats on a tiny real dataset (6 smoke images, 2 shards, mitsuba)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from synthgen.core.geometry import BOX_EDGES
from synthgen.dataset.bop_io import box_corners_model
from synthgen.dataset.manifest import dataset_shards, load_models_info
from synthgen.dataset.pipeline import run_render
from synthgen.dataset.shards import DecodedSample, ShardWriter, read_shard
from synthgen.inspect.preview import (
    AXIS_COLOURS,
    CAPTION_HEIGHT,
    GAP,
    HEADER_HEIGHT,
    INSTANCE_COLOURS,
    draw_tile,
    project_box,
    write_preview,
)
from synthgen.inspect.stats import (
    COLUMNS,
    PANEL_SIZE,
    bar_panel,
    dataset_stats,
    histogram_panel,
    nice_ticks,
    rotation_angle_density,
    write_stats,
)
from synthgen.inspect.stats import HEADER_HEIGHT as STATS_HEADER
from synthgen.scene.config import load_scene_config

SMOKE = Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml"
IMAGES = 6


@pytest.fixture(scope="module")
def smoke_dataset(tmp_path_factory) -> Path:
    cfg = load_scene_config(SMOKE)
    cfg = replace(
        cfg, output=replace(cfg.output, images=IMAGES, shard_size=3), render=replace(cfg.render, renderer="mitsuba")
    )
    out = tmp_path_factory.mktemp("smoke_dataset")
    run_render(cfg, out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def samples(smoke_dataset) -> list[DecodedSample]:
    return [s for entry in dataset_shards(smoke_dataset) for s in read_shard(entry.path)]


# ----------------------------------------------------------------------------- geometry and drawing (fast)


def test_box_corners_span_the_models_info_box_in_metres():
    info = {"min_x": -8.0, "min_y": -4.0, "min_z": 0.0, "size_x": 16.0, "size_y": 8.0, "size_z": 2.0}
    corners = box_corners_model(info)
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners.min(axis=0), [-0.008, -0.004, 0.0])
    np.testing.assert_allclose(corners.max(axis=0), [0.008, 0.004, 0.002])
    assert len(BOX_EDGES) == 12
    lengths = sorted(np.linalg.norm(corners[i] - corners[j]) for i, j in BOX_EDGES)
    np.testing.assert_allclose(lengths, [0.002] * 4 + [0.008] * 4 + [0.016] * 4)


def test_corners_behind_the_camera_are_not_projected():
    info = {"min_x": -50.0, "min_y": -50.0, "min_z": -50.0, "size_x": 100.0, "size_y": 100.0, "size_z": 100.0}
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    uv = project_box(K, np.eye(3), np.array([0.0, 0.0, 0.02]), info)  # the box straddles z = 0
    behind = box_corners_model(info)[:, 2] + 0.02 <= 1e-3
    assert behind.any() and (~behind).any()
    assert np.isnan(uv[behind]).all() and np.isfinite(uv[~behind]).all()


def test_tile_of_an_object_straddling_the_camera_is_drawn_and_clipped():
    info = {1: {"min_x": -50.0, "min_y": -50.0, "min_z": -50.0, "size_x": 100.0, "size_y": 100.0, "size_z": 100.0,
                "diameter": 173.2}}  # fmt: skip
    sample = DecodedSample(
        key="000000_000000",
        image=np.zeros((60, 80, 3), dtype=np.uint8),
        depth=None,
        K=np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]]),
        depth_scale=1.0,
        obj_ids=[1],
        poses=[(np.eye(3), np.array([0.03, 0.0, 0.02]))],
        gt_info=[{"visib_fract": 0.5}],
        masks=None,
        masks_visib=None,
        synthgen={"class_names": ["cube"]},
    )
    tile = np.asarray(draw_tile(sample, info, tile_width=160))
    assert tile.shape == (120, 160, 3)
    assert (tile == INSTANCE_COLOURS[0]).all(axis=2).sum() > 50


def test_rotation_angle_density_of_uniform_so3_integrates_to_one():
    a = np.linspace(0.0, math.pi, 100001)
    assert np.trapz(rotation_angle_density(a), a) == pytest.approx(1.0, abs=1e-6)


# rotation angle (deg) and axis of each instance of the hand-made dataset below, one image per row
# (none on a bin edge of the 10-degree histogram)
KNOWN_ROTATIONS = [[(0.0, (0, 0, 1)), (15.0, (1, 0, 0))], [(45.0, (0, 1, 1))], [(95.0, (1, 2, 3)), (135.0, (0, 0, 1))],
                   [(175.0, (-1, 1, 0)), (180.0, (0, 1, 0)), (179.0, (2, -1, 1))]]  # fmt: skip


def known_pose_dataset(folder: Path) -> tuple[list[float], list[float]]:
    """A folder of one shard holding only the JSON members stats reads, with rotations of known
    angle and origins at a known distance from the principal point; returns (angles, offsets)."""
    from scipy.spatial.transform import Rotation

    K = [200.0, 0.0, 79.5, 0.0, 180.0, 59.5, 0.0, 0.0, 1.0]
    angles, offsets = [], []
    folder.mkdir(parents=True)
    with ShardWriter(folder / "shard-000000.tar") as writer:
        for image, rotations in enumerate(KNOWN_ROTATIONS):
            key, gt = f"000000_{image:06d}", []
            for k, (angle, axis) in enumerate(rotations):
                rotvec = np.radians(angle) * np.asarray(axis, float) / np.linalg.norm(axis)
                t_mm = [10.0 * (k + 1), -20.0 * image, 400.0 + 50 * k]
                gt.append({"obj_id": 1, "cam_R_m2c": Rotation.from_rotvec(rotvec).as_matrix().ravel().tolist(),
                           "cam_t_m2c": t_mm})  # fmt: skip
                angles.append(angle)
                offsets.append(float(np.hypot(200.0 * t_mm[0] / t_mm[2], 180.0 * t_mm[1] / t_mm[2])))
            members = {
                "camera.json": {"cam_K": K, "depth_scale": 0.1},
                "gt.json": gt,
                "gt_info.json": [{"visib_fract": 1.0}] * len(gt),
            }
            writer.add(key, {f"{key}.{ext}": json.dumps(v).encode() for ext, v in members.items()})
    return angles, offsets


def test_stats_give_the_angle_of_known_rotations_and_the_offset_of_known_origins(tmp_path):
    angles, offsets = known_pose_dataset(tmp_path / "known")
    stats = dataset_stats(tmp_path / "known")
    assert stats["images"] == len(KNOWN_ROTATIONS) and stats["instances"] == len(angles)
    np.testing.assert_allclose(stats["rotation_angle_deg"], angles, rtol=0, atol=1e-5)
    np.testing.assert_allclose(stats["centre_offset_px"], offsets, rtol=1e-12, atol=1e-9)
    # and the histogram the stats sheet draws: 18 bins of 10 degrees, 180 in the last bin
    counts, _ = np.histogram(stats["rotation_angle_deg"], bins=18, range=(0.0, 180.0))
    assert counts[[0, 1, 4, 9, 13, 17]].tolist() == [1, 1, 1, 1, 1, 3] and counts.sum() == len(angles)


def test_nice_ticks_are_round_and_cover_the_range():
    assert nice_ticks(0.0, 1.0) == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert nice_ticks(0, 7, 5, integer=True) == [0.0, 2, 4, 6]
    ticks = nice_ticks(0.08, 0.2)
    assert 0.08 <= ticks[0] and ticks[-1] <= 0.2 and len(ticks) >= 3


def test_panels_have_the_requested_size_and_are_not_blank():
    hist = histogram_panel((300, 200), [("v", np.random.default_rng(0).normal(size=50), (0, 0, 255))], bins=10,
                           value_range=(-3, 3), title="t", xlabel="x")  # fmt: skip
    bars = bar_panel((300, 200), ["a", "bb"], [3, 5], title="c", horizontal=True)
    for panel in (hist, bars):
        assert panel.size == (300, 200)
        assert np.asarray(panel).std() > 10


# ----------------------------------------------------------------------------- preview on a real dataset


@pytest.mark.slow
@pytest.mark.parametrize("n", [4, 16])
def test_preview_sheet_has_the_size_of_its_grid(smoke_dataset, tmp_path, n):
    out = write_preview(smoke_dataset, tmp_path / "preview.png", n=n)
    with Image.open(out) as im:
        sheet = np.asarray(im.convert("RGB"))
    shown = min(n, IMAGES)
    cols = min(4, shown)
    rows = math.ceil(shown / cols)
    tile_h = round(120 * 320 / 160)
    assert sheet.shape == (HEADER_HEIGHT + rows * (CAPTION_HEIGHT + tile_h + GAP), cols * 320 + (cols + 1) * GAP, 3)
    assert sheet.std() > 10
    for colour in (INSTANCE_COLOURS[0], INSTANCE_COLOURS[1], *AXIS_COLOURS):
        assert (sheet == colour).all(axis=2).sum() > 20, f"colour {colour} not drawn; see {out}"


@pytest.mark.slow
def test_preview_of_an_unknown_split_names_the_splits(smoke_dataset, tmp_path):
    with pytest.raises(ValueError, match="split 'val' not found"):
        write_preview(smoke_dataset, tmp_path / "p.png", split="val")


@pytest.mark.slow
def test_projected_box_encloses_every_visible_mask(smoke_dataset, samples):
    models_info = load_models_info(smoke_dataset)
    checked = 0
    for sample in samples:
        for k, (obj_id, (R, t)) in enumerate(zip(sample.obj_ids, sample.poses, strict=True)):
            vs, us = np.nonzero(sample.masks_visib[k] | sample.masks[k])
            if us.size == 0:
                continue
            uv = project_box(sample.K, R, t, models_info[obj_id])
            assert np.isfinite(uv).all()
            # mask pixels are pixel centres inside the silhouette; 1 px for rasterisation
            assert uv[:, 0].min() - 1 <= us.min() and us.max() <= uv[:, 0].max() + 1, sample.key
            assert uv[:, 1].min() - 1 <= vs.min() and vs.max() <= uv[:, 1].max() + 1, sample.key
            checked += 1
    assert checked >= IMAGES


@pytest.mark.slow
def test_box_edges_are_drawn_in_the_instance_colour_where_they_project(smoke_dataset, samples):
    models_info = load_models_info(smoke_dataset)
    hits = total = 0
    for sample in samples:
        tile = np.asarray(draw_tile(sample, models_info, tile_width=320))
        scale = 320 / sample.image.shape[1]
        for k, (obj_id, (R, t)) in enumerate(zip(sample.obj_ids, sample.poses, strict=True)):
            colour = INSTANCE_COLOURS[k % len(INSTANCE_COLOURS)]
            uv = (project_box(sample.K, R, t, models_info[obj_id]) + 0.5) * scale - 0.5
            for i, j in BOX_EDGES:
                for f in (0.25, 0.5, 0.75):
                    u, v = np.round(uv[i] + f * (uv[j] - uv[i])).astype(int)
                    if 2 <= u < tile.shape[1] - 2 and 2 <= v < tile.shape[0] - 2:
                        total += 1
                        hits += (tile[v - 1 : v + 2, u - 1 : u + 2] == colour).all(axis=2).any()
    # other boxes, axes and labels are drawn over some edge points
    assert total > 50 and hits / total > 0.7


# ----------------------------------------------------------------------------- stats on a real dataset


@pytest.mark.slow
def test_stats_counts_agree(smoke_dataset):
    stats = dataset_stats(smoke_dataset)
    assert stats["images"] == IMAGES == len(stats["objects_per_image"])
    assert stats["instances"] == int(stats["objects_per_image"].sum()) == sum(stats["class_counts"].values())
    assert set(stats["class_counts"]) == {"die"}
    for name in ("t_x", "t_y", "t_z", "centre_offset_px", "rotation_angle_deg", "visib_fract", "in_view_fract"):
        assert stats[name].shape == (stats["instances"],), name


@pytest.mark.slow
def test_stats_values_lie_in_the_scene_ranges(smoke_dataset):
    stats = dataset_stats(smoke_dataset)
    assert stats["z_range"] == [0.08, 0.2]
    assert ((stats["t_z"] >= 0.08 - 1e-6) & (stats["t_z"] <= 0.2 + 1e-6)).all()
    assert ((stats["visib_fract"] >= 0) & (stats["visib_fract"] <= 1)).all()
    assert (stats["in_view_fract"] >= 0.8).all()
    assert ((stats["objects_per_image"] >= 1) & (stats["objects_per_image"] <= 2)).all()


@pytest.mark.slow
def test_stats_rotation_angles_are_the_angles_of_the_stored_rotations(smoke_dataset, samples):
    from scipy.spatial.transform import Rotation

    stats = dataset_stats(smoke_dataset)
    stored = [np.degrees(Rotation.from_matrix(R).magnitude()) for s in samples for R, _ in s.poses]
    np.testing.assert_allclose(stats["rotation_angle_deg"], stored, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_view_direction_rotated_into_the_camera_points_from_object_to_camera(smoke_dataset, samples):
    stats = dataset_stats(smoke_dataset)
    az, el = np.radians(stats["view_azimuth_deg"]), np.radians(stats["view_elevation_deg"])
    d_model = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    poses = [pose for s in samples for pose in s.poses]
    for d, (R, t) in zip(d_model, poses, strict=True):
        np.testing.assert_allclose(R @ d, -t / np.linalg.norm(t), atol=1e-6)
    np.testing.assert_allclose(stats["t_z"], [t[2] for _, t in poses])


@pytest.mark.slow
def test_stats_sheet_has_eleven_panels_and_is_not_blank(smoke_dataset, tmp_path):
    out = write_stats(smoke_dataset, tmp_path / "stats.png")
    with Image.open(out) as im:
        sheet = np.asarray(im.convert("RGB"))
    assert sheet.shape == (STATS_HEADER + 4 * PANEL_SIZE[1], COLUMNS * PANEL_SIZE[0], 3)
    assert sheet.std() > 10
    figures = json.loads(out.with_suffix(".json").read_text())
    assert figures["exposure"]["mode"] == "auto" and figures["instances"] == dataset_stats(smoke_dataset)["instances"]


@pytest.mark.slow
def test_stats_brightness_is_measured_in_the_stored_image_within_mask_visib(smoke_dataset, samples):
    from synthgen.finish.exposure import object_brightness

    stats = dataset_stats(smoke_dataset)
    expected = [object_brightness(s.image, m) for s in samples for m in s.masks_visib]
    np.testing.assert_array_equal(stats["brightness_median_px"], [e[0] for e in expected])
    np.testing.assert_array_equal(stats["clipped_share"], [e[1] for e in expected])
    assert 0 < stats["brightness"]["brightness_median"] < 255 and stats["brightness"]["instances_measured"] > 0
