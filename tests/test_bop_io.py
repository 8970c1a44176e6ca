from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from synthgen.assets.mesh import read_ply
from synthgen.core.geometry import random_rotations
from synthgen.dataset import bop_io


def pycocotools_rle_counts(mask: np.ndarray) -> list[int]:
    """pycocotools' rleEncode (maskApi.c), transcribed as a plain loop: walk the pixels
    column-major, emit the length of each run, starting with a run of 0s (maybe empty)."""
    flat = np.asarray(mask, dtype=bool).ravel(order="F")
    counts, current, run = [], False, 0
    for pixel in flat:
        if pixel != current:
            counts.append(run)
            run, current = 0, not current
        run += 1
    counts.append(run)
    return counts


# ----------------------------------------------------------------------------- poses, camera


def test_pose_round_trips_through_millimetres():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R, t = random_rotations(rng), rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 3.0])
        cam_R, cam_t = bop_io.pose_to_bop(R, t)
        assert len(cam_R) == 9 and len(cam_t) == 3
        assert all(type(x) is float for x in cam_R + cam_t)
        np.testing.assert_allclose(cam_t, t * 1000.0, rtol=0, atol=1e-9)
        R2, t2 = bop_io.pose_from_bop(cam_R, cam_t)
        np.testing.assert_array_equal(R2, R)
        np.testing.assert_allclose(t2, t, rtol=0, atol=1e-12)


def test_pose_to_bop_stores_rotation_row_major():
    R = np.arange(9, dtype=float).reshape(3, 3)
    cam_R, _ = bop_io.pose_to_bop(R, np.zeros(3))
    assert cam_R == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]


def test_pose_to_bop_rejects_wrong_shapes():
    with pytest.raises(ValueError, match="3x3"):
        bop_io.pose_to_bop(np.eye(4), np.zeros(3))
    with pytest.raises(ValueError, match=r"\(3,\)"):
        bop_io.pose_to_bop(np.eye(3), np.zeros(4))


def test_camera_record_is_bop_cam_k_and_depth_scale():
    K = np.array([[600.0, 0, 319.5], [0, 610.0, 239.5], [0, 0, 1]])
    cam = bop_io.camera_to_bop(K, 0.1)
    assert cam == {"cam_K": [600.0, 0.0, 319.5, 0.0, 610.0, 239.5, 0.0, 0.0, 1.0], "depth_scale": 0.1}
    K2, scale = bop_io.camera_from_bop(json.loads(json.dumps(cam)))
    np.testing.assert_array_equal(K2, K)
    assert scale == 0.1


# ----------------------------------------------------------------------------- depth


def test_depth_png_value_follows_bop_depth_scale():
    depth = np.array([[0.0, 1.2345], [0.0001, 6.5535]])
    np.testing.assert_array_equal(bop_io.depth_to_png_u16(depth, 0.1), [[0, 12345], [1, 65535]])
    np.testing.assert_array_equal(bop_io.depth_to_png_u16(depth, 1.0), [[0, 1234], [0, 6554]])


def test_depth_round_trip_is_within_half_a_depth_step():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.05, 6.5, (40, 30)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    for scale in (0.1, 1.0):
        back = bop_io.depth_from_png_u16(bop_io.depth_to_png_u16(depth, scale), scale)
        assert back.dtype == np.float32 and back.shape == depth.shape
        assert np.abs(back - depth).max() <= scale / 2000.0 + 1e-6
        assert np.array_equal(back == 0, depth == 0)


def test_depth_beyond_uint16_names_the_max_depth_and_a_scale_that_fits():
    depth = np.zeros((4, 4))
    depth[1, 2] = 7.25
    with pytest.raises(ValueError, match=r"7\.2500 m.*depth_scale=0\.1.*larger depth_scale") as info:
        bop_io.depth_to_png_u16(depth, 0.1)
    suggested = float(re.search(r"e\.g\. ([0-9.]+)", str(info.value)).group(1))
    values = bop_io.depth_to_png_u16(depth, suggested)
    assert values.max() <= 65535


def test_negative_or_nan_depth_is_rejected():
    with pytest.raises(ValueError, match="negative"):
        bop_io.depth_to_png_u16(np.full((2, 2), -0.1))
    with pytest.raises(ValueError, match="NaN"):
        bop_io.depth_to_png_u16(np.full((2, 2), np.nan))
    with pytest.raises(ValueError, match="depth_scale"):
        bop_io.depth_to_png_u16(np.zeros((2, 2)), 0.0)


# ----------------------------------------------------------------------------- RLE


def test_rle_of_a_3x2_mask_matches_a_hand_computation():
    mask = np.array([[0, 1], [1, 1], [0, 0]], dtype=bool)
    # column-major: column 0 = 0 1 0, column 1 = 1 1 0 -> 0 1 0 1 1 0
    # runs: one 0, one 1, one 0, two 1s, one 0
    assert bop_io.mask_to_rle(mask) == {"counts": [1, 1, 1, 2, 1], "size": [3, 2]}


def test_rle_starts_with_a_zero_count_when_the_first_pixel_is_set():
    mask = np.array([[1, 0], [1, 0], [0, 1]], dtype=bool)  # column-major: 1 1 0 0 0 1
    assert bop_io.mask_to_rle(mask)["counts"] == [0, 2, 3, 1]
    assert bop_io.mask_to_rle(np.ones((3, 2), bool))["counts"] == [0, 6]
    assert bop_io.mask_to_rle(np.zeros((3, 2), bool))["counts"] == [6]


def test_rle_matches_the_pycocotools_definition_and_round_trips():
    rng = np.random.default_rng(2)
    for shape in [(1, 1), (1, 7), (7, 1), (5, 9), (24, 32)]:
        for density in (0.0, 0.2, 0.8, 1.0):
            mask = rng.random(shape) < density
            rle = bop_io.mask_to_rle(mask)
            assert rle["size"] == list(shape)
            assert rle["counts"] == pycocotools_rle_counts(mask)
            assert sum(rle["counts"]) == mask.size
            back = bop_io.rle_to_mask(json.loads(json.dumps(rle)))
            assert back.dtype == bool and np.array_equal(back, mask)


@settings(max_examples=300, deadline=None)
@given(
    height=st.integers(1, 9),
    width=st.integers(1, 12),
    density=st.sampled_from([0.0, 0.1, 0.5, 0.9, 1.0]),
    empty_left=st.integers(0, 12),
    empty_right=st.integers(0, 12),
    seed=st.integers(0, 2**16),
)
def test_rle_of_masks_with_empty_columns_on_either_side_matches_pycocotools(
    height, width, density, empty_left, empty_right, seed
):
    # mask_to_rle flattens only the columns between the first and the last set one: the
    # empty columns around them must come out as the same runs of 0s pycocotools counts.
    mask = np.random.default_rng(seed).random((height, width)) < density
    mask[:, :empty_left] = False
    mask[:, max(0, width - empty_right) :] = False
    rle = bop_io.mask_to_rle(mask)
    assert rle["counts"] == pycocotools_rle_counts(mask)
    assert all(c > 0 for c in rle["counts"][1:])
    assert np.array_equal(bop_io.rle_to_mask(rle), mask)


def test_rle_with_counts_not_summing_to_the_image_is_rejected():
    with pytest.raises(ValueError, match="sum to 5"):
        bop_io.rle_to_mask({"counts": [1, 4], "size": [3, 2]})
    with pytest.raises(ValueError, match="compressed"):
        bop_io.rle_to_mask({"counts": "PPYo0", "size": [3, 2]})


def test_mask_files_are_keyed_by_the_gt_index_as_strings_and_round_trip():
    masks = [np.eye(3, 2, k=k, dtype=bool) for k in range(3)]
    rles = [bop_io.mask_to_rle(m) for m in masks]
    on_disk = json.loads(json.dumps(bop_io.rles_to_bop(rles)))
    assert list(on_disk) == ["0", "1", "2"] and on_disk["2"] == rles[2]
    assert {int(k): v for k, v in on_disk.items()} == dict(enumerate(rles))  # bop_imagewise.io_load_masks
    assert bop_io.rles_from_bop(on_disk) == rles
    assert bop_io.rles_from_bop(dict(reversed(on_disk.items()))) == rles  # order by index, not by position
    assert bop_io.rles_to_bop([]) == {} and bop_io.rles_from_bop({}) == []


def test_mask_files_of_format_version_1_are_bare_lists_and_still_read():
    rles = [bop_io.mask_to_rle(np.eye(4, dtype=bool)), bop_io.mask_to_rle(np.ones((4, 4), bool))]
    assert bop_io.rles_from_bop(rles) == rles


def test_mask_files_whose_keys_are_not_the_gt_indices_are_rejected():
    rle = bop_io.mask_to_rle(np.ones((2, 2), bool))
    with pytest.raises(ValueError, match=r"indices \"0\" .. \"1\" of gt.json.*\['0', '2'\]"):
        bop_io.rles_from_bop({"0": rle, "2": rle})
    with pytest.raises(ValueError, match=r"indices .*\['0', 'a'\]"):
        bop_io.rles_from_bop({"0": rle, "a": rle})
    with pytest.raises(ValueError, match="indices"):
        bop_io.rles_from_bop({"1": rle, "01": rle})  # both int 1
    with pytest.raises(ValueError, match="got str"):
        bop_io.rles_from_bop("0")


# ----------------------------------------------------------------------------- models


def test_models_info_entry_is_in_millimetres_with_bop_fields(registry):
    turn = [[-1.0, 0, 0, 0.002], [0, -1.0, 0, 0], [0, 0, 1.0, 0.001], [0, 0, 0, 1.0]]
    info = dataclasses.replace(
        registry.get("die"),
        symmetries_discrete=(tuple(np.ravel(turn)),),
        symmetries_continuous=(((0.0, 0.0, 1.0), (0.0, 0.0, 0.003)),),
    )
    entry = bop_io.models_info_entry(info)
    assert set(entry) == {
        "diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z",
        "symmetries_discrete", "symmetries_continuous",
    }  # fmt: skip
    assert entry["diameter"] == pytest.approx(info.diameter * 1000)
    assert entry["min_x"] == pytest.approx(-8.0) and entry["size_z"] == pytest.approx(16.0, abs=1e-3)
    (T,) = entry["symmetries_discrete"]
    assert len(T) == 16
    np.testing.assert_allclose(np.reshape(T, (4, 4))[:3, :3], np.asarray(turn)[:3, :3])  # rotation unscaled
    np.testing.assert_allclose(np.reshape(T, (4, 4))[:3, 3], [2.0, 0.0, 1.0])  # translation in mm
    assert entry["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 3.0]}]
    json.dumps(entry, allow_nan=False)  # plain JSON


def test_write_models_folder_writes_the_die_in_millimetres(tmp_path, registry):
    models = bop_io.write_models_folder(tmp_path, registry, ["die", "die"])
    assert models == tmp_path / "models"
    ply = models / "obj_000001.ply"
    mesh = read_ply(ply)
    extent = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
    np.testing.assert_allclose(extent, 16.0, atol=0.01)
    assert mesh.vertex_colors is not None and mesh.uv is not None
    assert len(np.unique(mesh.vertex_colors, axis=0)) > 1  # the texture is baked, not a flat grey
    header = ply.read_bytes()[:1000].decode("ascii", "replace")
    assert "property float texture_u" in header and "comment TextureFile obj_000001.png" in header
    assert (models / "obj_000001.png").exists()
    info = json.loads((models / "models_info.json").read_text())
    assert list(info) == ["1"]
    assert info["1"]["diameter"] == pytest.approx(25.37, abs=0.01)
    assert [info["1"][f"size_{a}"] for a in "xyz"] == pytest.approx(list(extent), abs=0.01)
    assert not [p.name for p in models.iterdir() if ".tmp" in p.name]


def test_models_ply_is_readable_by_trimesh(tmp_path, registry):
    import trimesh

    models = bop_io.write_models_folder(tmp_path, registry, ["die"])
    mesh = trimesh.load(models / "obj_000001.ply", process=False)
    assert len(mesh.faces) == len(registry.mesh("die").faces)
    assert mesh.extents == pytest.approx([16.0, 16.0, 16.0], abs=0.01)
