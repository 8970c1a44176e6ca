"""import-bop and check on BOP splits as BOP's own tools write them (tests/bop_real_fixture.py).

Part 1: LM-O's 6-decimal, slightly non-orthonormal rotations and its [-1, -1, -1, -1] boxes of
instances with no visible pixel. Part 4: the layouts of other BOP datasets (ITODD's gray/ and
depth TIFFs, T-LESS's depth_scale 0.1, scene_camera's cam_R_w2c / cam_t_w2c, scenes without
scene_gt_info.json, per-scene image sizes, 16-bit depth, models_eval/).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from bop_real_fixture import NO_BOX, Placement, SceneSpec, lmo_scene, write_split
from PIL import Image

from synthgen.core.geometry import nearest_rotation
from synthgen.dataset.bop_convert import BopFormatError, export_bop, import_bop
from synthgen.dataset.manifest import read_manifest
from synthgen.dataset.shards import ROTATION_ATOL, SampleError, ShardWriter, decode_sample, iter_shard, pose_problem
from synthgen.qa import check_dataset

QUARTER_K = (143.10285, 0.0, 81.315275, 0.0, 143.3926075, 60.5122475, 0.0, 0.0, 1.0)  # LM-O's K at 160 x 120


@pytest.fixture(scope="module")
def lmo(tmp_path_factory) -> Path:
    """An LM-O-like test split: ROOT/models, ROOT/models_eval, ROOT/test/000002 (images 3 and 97)."""
    root = tmp_path_factory.mktemp("lmo") / "lmo"
    write_split(root, {2: lmo_scene()})
    return root


@pytest.fixture(scope="module")
def lmo_imported(lmo, tmp_path_factory) -> Path:
    return import_bop(lmo / "test", lmo / "models", tmp_path_factory.mktemp("lmo_imported") / "data")


def small_scene(**changes) -> SceneSpec:
    """Two 160 x 120 images: a box partly in front of a can, and the egg box alone."""
    images = {
        0: [Placement(1, (-20.0, 0.0, 300.0)), Placement(5, (15.0, 5.0, 360.0))],
        1: [Placement(10, (0.0, 0.0, 320.0))],
    }
    return SceneSpec(images=images, **{"size": (160, 120), "K": QUARTER_K, **changes})


def samples(root: Path) -> dict[str, dict[str, bytes]]:
    return {key: fields for shard in sorted(root.rglob("shard-*.tar")) for key, fields in iter_shard(shard)}


def rewrite(root: Path, key: str, member: str, edit) -> None:
    """Replace KEY.MEMBER (JSON) in the dataset's only shard and update dataset.json."""
    shard = root / "shard-000000.tar"
    items = list(iter_shard(shard))
    with ShardWriter(shard) as writer:
        for k, fields in items:
            if k == key:
                fields[member] = json.dumps(edit(json.loads(fields[member]))).encode()
            writer.add(k, {f"{k}.{ext}": data for ext, data in fields.items()})
    manifest = json.loads((root / "dataset.json").read_text())
    manifest["shards"]["shard-000000.tar"].update(bytes=writer.record.bytes, sha256=writer.record.sha256)
    (root / "dataset.json").write_text(json.dumps(manifest))


# ----------------------------------------------------------------------------- part 1: rotations


def test_nearest_rotation_undoes_rounding_and_never_mirrors():
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R_true = q * np.sign(np.linalg.det(q))
    rounded = np.round(R_true + rng.normal(0.0, 1e-4, (3, 3)), 6)
    R = nearest_rotation(rounded)
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-14 and abs(np.linalg.det(R) - 1.0) < 1e-14
    assert np.linalg.norm(R - rounded) <= np.linalg.norm(R_true - rounded)  # nearest: no farther than the truth
    assert np.abs(R - R_true).max() < 3e-4
    assert np.linalg.det(nearest_rotation(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


def test_the_fixture_has_rotations_the_old_1e4_tolerance_refused(lmo):
    """The premise of the issue, reproduced: BOP-style 6-decimal rotations off by ~1e-4 from their source."""
    scene_gt = json.loads((lmo / "test" / "000002" / "scene_gt.json").read_text())
    rotations = [np.asarray(g["cam_R_m2c"]).reshape(3, 3) for gts in scene_gt.values() for g in gts]
    assert all(len(repr(v).split(".")[-1]) <= 6 for g in scene_gt["3"] for v in g["cam_R_m2c"])
    refused = [R for R in rotations if pose_problem(R, np.zeros(3), atol=1e-4) is not None]
    assert refused and all(pose_problem(R, np.zeros(3)) is None for R in rotations)


def test_import_stores_the_nearest_rotation_and_records_the_largest_correction(lmo, lmo_imported, capsys):
    scene_gt = json.loads((lmo / "test" / "000002" / "scene_gt.json").read_text())
    largest, where = 0.0, None
    for key, fields in samples(lmo_imported).items():
        im_id = str(int(key.split("_")[1]))
        for i, (stored, imported) in enumerate(zip(scene_gt[im_id], json.loads(fields["gt.json"]), strict=True)):
            R_bop = np.asarray(stored["cam_R_m2c"]).reshape(3, 3)
            R = np.asarray(imported["cam_R_m2c"]).reshape(3, 3)
            assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12 and abs(np.linalg.det(R) - 1) < 1e-12
            assert np.allclose(R, nearest_rotation(R_bop), atol=1e-15, rtol=0)
            assert imported["cam_t_m2c"] == stored["cam_t_m2c"] and imported["obj_id"] == stored["obj_id"]
            change = float(np.abs(R - R_bop).max())
            if change > largest:
                largest, where = change, f"image {im_id}: instance {i}"
    record = read_manifest(lmo_imported)["import_bop"]
    assert record["rotations_corrected"] == 6
    assert record["max_rotation_correction"] == pytest.approx(largest, abs=1e-15) and 5e-5 < largest < 1e-3
    assert record["max_rotation_correction_at"].endswith(f"scene_gt.json: {where}")


def test_import_prints_the_largest_rotation_correction(lmo, tmp_path, capsys):
    import_bop(lmo / "test", lmo / "models", tmp_path / "data")
    err = capsys.readouterr().err
    assert "6 rotations re-orthonormalised (nearest proper rotation, SVD); largest change max |R* - R| = " in err


def test_an_exact_rotation_is_imported_unchanged(lmo, tmp_path):
    spec = small_scene(source_error=0.0)
    write_split(tmp_path / "bop", {1: spec}, models_eval=False)
    path = tmp_path / "bop" / "test" / "000001" / "scene_gt.json"
    scene_gt = json.loads(path.read_text())
    for gts in scene_gt.values():  # float64-exact rotations, as synthgen's export writes them
        for g in gts:
            g["cam_R_m2c"] = nearest_rotation(np.asarray(g["cam_R_m2c"]).reshape(3, 3)).reshape(-1).tolist()
    path.write_text(json.dumps(scene_gt))
    out = import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")
    imported = [json.loads(f["gt.json"]) for f in samples(out).values()]
    assert [g["cam_R_m2c"] for gts in imported for g in gts] == [
        g["cam_R_m2c"] for gts in scene_gt.values() for g in gts
    ]
    assert read_manifest(out)["import_bop"]["rotations_corrected"] == 0


@pytest.mark.parametrize(
    ("name", "edit"),
    [("scaled by 1.05", lambda R: 1.05 * R), ("a reflection", lambda R: R * np.array([[1.0], [1.0], [-1.0]]))],
)
def test_import_refuses_a_matrix_that_is_clearly_no_rotation_naming_file_image_and_instance(tmp_path, name, edit):
    write_split(tmp_path / "bop", {1: small_scene()}, models_eval=False)
    path = tmp_path / "bop" / "test" / "000001" / "scene_gt.json"
    scene_gt = json.loads(path.read_text())
    scene_gt["1"][0]["cam_R_m2c"] = edit(np.asarray(scene_gt["1"][0]["cam_R_m2c"]).reshape(3, 3)).reshape(-1).tolist()
    path.write_text(json.dumps(scene_gt))
    pattern = rf"scene_gt\.json: image 1: instance 0: cam_R_m2c .* is not a rotation .* to {ROTATION_ATOL:g}"
    with pytest.raises(BopFormatError, match=pattern):
        import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")
    assert not (tmp_path / "data" / "dataset.json").exists()


def _bop_sample(R: list[float]) -> dict[str, bytes]:
    buf = io.BytesIO()
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(buf, format="PNG")
    gt = [{"obj_id": 1, "cam_R_m2c": R, "cam_t_m2c": [0.0, 0.0, 800.0]}]
    return {"rgb.png": buf.getvalue(), "camera.json": json.dumps({"cam_K": list(QUARTER_K)}).encode(),
            "gt.json": json.dumps(gt).encode()}  # fmt: skip


def test_decoder_accepts_bop_rotations_as_published_and_states_its_tolerance_when_refusing():
    """A bop-webdataset converted by BOP's own tools keeps the 6-decimal rotations: they decode."""
    lmo_like = [0.969887, 0.243937, -0.015362, -0.068961, 0.213596, -0.974488, -0.234441, 0.946078, 0.223928]
    R = np.asarray(lmo_like).reshape(3, 3)
    assert np.abs(R @ R.T - np.eye(3)).max() > 1e-4  # what the 1e-4 tolerance refused
    decoded = decode_sample(_bop_sample(lmo_like), source="x:k", key="k")
    assert np.array_equal(decoded.poses[0][0], R)
    for bad in ((1.02 * R).reshape(-1).tolist(), (R @ np.diag([1.0, 1.0, -1.0])).reshape(-1).tolist()):
        with pytest.raises(
            SampleError, match=rf"instance 0: cam_R_m2c .* not a rotation .* det \+1 to {ROTATION_ATOL:g}"
        ):
            decode_sample(_bop_sample(bad), source="x:k", key="k")


# ----------------------------------------------------------------------------- part 1: no visible pixel


def test_lmo_like_split_passes_check_with_its_hidden_and_truncated_instances(lmo, lmo_imported):
    scene_gt_info = json.loads((lmo / "test" / "000002" / "scene_gt_info.json").read_text())
    hidden = scene_gt_info["97"][1]
    assert hidden["px_count_visib"] == 0 and hidden["bbox_obj"] == NO_BOX and hidden["px_count_all"] > 0
    assert scene_gt_info["97"][2]["bbox_obj"][0] < 0 < scene_gt_info["97"][2]["px_count_visib"]  # truncated
    assert scene_gt_info["3"][2]["px_count_valid"] < scene_gt_info["3"][2]["px_count_all"]  # depth holes
    report = check_dataset(lmo_imported)
    assert report.ok, report.text()
    assert {"decode", "mask", "gt_info"} <= set(report.applied) and report.checked_samples == 2


def test_check_refuses_a_box_for_an_instance_without_visible_pixels(lmo_imported, tmp_path):
    import shutil

    root = Path(shutil.copytree(lmo_imported, tmp_path / "data"))

    def recompute(infos):
        infos[1]["bbox_obj"] = [300, 210, 40, 30]  # what the old check wanted: a box recomputed from the model
        return infos

    rewrite(root, "000002_000097", "gt_info.json", recompute)
    report = check_dataset(root)
    where = {(f.check, f.key, f.instance) for f in report.failures}
    assert where == {("gt_info", "000002_000097", 1)}, report.text()
    assert (
        "bbox_obj [300, 210, 40, 30] (px_count_visib is 0: BOP's calc_gt_info writes [-1, -1, -1, -1])" in report.text()
    )


def test_check_allows_another_renderers_edge_pixels_in_px_count_visib_but_not_more(lmo_imported, tmp_path):
    import shutil

    root = Path(shutil.copytree(lmo_imported, tmp_path / "data"))
    infos = json.loads(samples(root)["000002_000003"]["gt_info.json"])

    def shift(delta):
        def edit(values):
            values[1]["px_count_visib"] = infos[1]["px_count_visib"] + delta
            values[1]["visib_fract"] = values[1]["px_count_visib"] / values[1]["px_count_all"]
            return values

        return edit

    rewrite(root, "000002_000003", "gt_info.json", shift(3))
    assert check_dataset(root).ok
    rewrite(root, "000002_000003", "gt_info.json", shift(-int(0.3 * infos[1]["px_count_visib"])))
    report = check_dataset(root)
    assert {(f.check, f.instance) for f in report.failures} == {("gt_info", 1)}, report.text()
    assert "px_count_visib" in report.text() and "tolerance" in report.text()


def test_annotation_of_an_instance_without_visible_pixels_has_bop_no_box():
    import trimesh

    from synthgen.finish.annotate import annotate_instances

    box = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    ids = np.zeros((120, 160), np.int64)
    ids[30:90, 40:120] = 1  # instance 1 covers the whole view of instance 2
    objects = [
        (1, box.vertices, box.faces, True, np.eye(3), np.array([0.0, 0.0, 0.3])),
        (2, box.vertices, box.faces, True, np.eye(3), np.array([0.0, 0.0, 0.5])),
    ]
    front, hidden = annotate_instances(ids, np.full((120, 160), 0.3), objects, K)
    assert hidden.px_count_visib == 0 and hidden.px_count_all > 0
    assert hidden.gt_info()["bbox_obj"] == NO_BOX and hidden.gt_info()["bbox_visib"] == NO_BOX
    assert front.bbox_obj != tuple(NO_BOX) and front.px_count_visib > 0


def test_check_tolerances_cover_bop_s_half_pixel_opengl_sampling():
    """Measure: BOP-style masks and boxes (tests/bop_real_fixture.py's render) against our silhouettes,
    on 90 poses of the three LM-O-sized objects, 0.7-1.4 m, some over the image border."""
    from bop_real_fixture import LMO_K, _random_rotation, bop_render_depth, calc_2d_bbox, meshes_mm

    from synthgen.core.silhouette import silhouette
    from synthgen.inspect.checks.foreign_tolerance import (
        FOREIGN_BBOX_TOL_PX,
        FOREIGN_MASK_MIN_IOU,
        count_tolerance,
        edge_band,
    )
    from synthgen.inspect.checks.pixels import iou

    rng = np.random.default_rng(0)
    K, size = np.asarray(LMO_K).reshape(3, 3), (640, 480)
    meshes = meshes_mm()
    ious, layers, boxes, counts = [], [], [], []
    for trial in range(90):
        mesh = meshes[(1, 5, 10)[trial % 3]]
        R = np.round(_random_rotation(rng) + rng.normal(0.0, 6e-5, (3, 3)), 6)
        z = rng.uniform(700.0, 1400.0)
        t = np.array([rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.3, 0.3) * z, z])
        theirs = bop_render_depth(mesh, R, t, K, size) > 0
        large = bop_render_depth(mesh, R, t, K, size, canvas=3) > 0
        if not theirs.any():
            continue
        sil = silhouette(np.asarray(mesh.vertices) / 1000.0, mesh.faces, nearest_rotation(R), t / 1000.0, K, size)
        ours = sil.image_mask()
        assert not ((theirs ^ ours) & ~edge_band(ours, border_is_edge=False)).any()  # differences only at edges
        ious.append(iou(theirs, ours))
        layers.append(int((theirs ^ ours).sum()) / int((edge_band(ours, border_is_edge=False) & ours).sum()))
        x, y, w, h = sil.bbox()
        boxes.append(max(abs(a - b) for a, b in zip(calc_2d_bbox(large, size), (x, y, w - 1, h - 1), strict=True)))
        counts.append(abs(int(large.sum()) - sil.px_count_all) / count_tolerance(sil.mask, border_is_edge=True))
    assert len(ious) > 80 and min(ious) < 0.99  # the half-pixel shift does show
    assert all(overlap >= FOREIGN_MASK_MIN_IOU or layer <= 1.0 for overlap, layer in zip(ious, layers, strict=True))
    assert max(layers) < 0.75 and max(boxes) <= FOREIGN_BBOX_TOL_PX - 1 and max(counts) < 0.5


# ----------------------------------------------------------------------------- part 4: other datasets' layouts


def test_itodd_gray_tiff_and_depth_tiff_import_decode_check_and_export(tmp_path):
    write_split(tmp_path / "bop", {1: small_scene(image="gray", depth_ext=".tif")}, models_eval=False)
    scene = tmp_path / "bop" / "test" / "000001"
    out = import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")
    fields = samples(out)["000001_000000"]
    assert "gray.tiff" in fields and "rgb.png" not in fields and "depth.png" in fields
    assert fields["gray.tiff"] == (scene / "gray" / "000000.tif").read_bytes()
    decoded = decode_sample(fields, source="x:k", key="k")
    gray = np.asarray(Image.open(scene / "gray" / "000000.tif"))
    assert decoded.image.shape == (120, 160, 3) and all(np.array_equal(decoded.image[..., c], gray) for c in range(3))
    values = cv2.imread(str(scene / "depth" / "000000.tif"), cv2.IMREAD_UNCHANGED)
    assert np.allclose(decoded.depth, values / 1000.0, atol=1e-6)
    assert json.loads(fields["synthgen.json"])["converted"] == [
        "depth/000000.tif -> depth.png (the same uint16 values)"
    ]
    report = check_dataset(out)
    assert report.ok, report.text()
    back = export_bop(out, tmp_path / "back")
    assert (back / "000001" / "gray" / "000000.tif").read_bytes() == (scene / "gray" / "000000.tif").read_bytes()


def test_a_16_bit_gray_image_is_refused_naming_its_mode(tmp_path):
    write_split(tmp_path / "bop", {1: small_scene(image="gray")}, models_eval=False)
    cv2.imwrite(str(tmp_path / "bop" / "test" / "000001" / "gray" / "000001.tif"), np.full((120, 160), 900, np.uint16))
    with pytest.raises(BopFormatError, match=r"gray/000001\.tif: PIL mode I;16 \(expected 8-bit gray or RGB"):
        import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")


def test_tless_depth_scale_of_a_tenth_decodes_to_metres_and_checks(tmp_path):
    write_split(tmp_path / "bop", {1: small_scene(depth_scale=0.1)}, models_eval=False)
    scene = tmp_path / "bop" / "test" / "000001"
    out = import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")
    decoded = decode_sample(samples(out)["000001_000000"], source="x:k", key="k")
    values = cv2.imread(str(scene / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert values.max() > 10000  # 0.1 mm units: a table at 1.3 m is 13,000
    assert decoded.depth_scale == 0.1 and np.allclose(decoded.depth, values * 0.1 / 1000.0, atol=1e-6)
    report = check_dataset(out)
    assert report.ok, report.text()


def test_scene_camera_w2c_pose_travels_re_orthonormalised(tmp_path):
    write_split(tmp_path / "bop", {1: small_scene(w2c=True)}, models_eval=False)
    cam_path = tmp_path / "bop" / "test" / "000001" / "scene_camera.json"
    scene_camera = json.loads(cam_path.read_text())
    out = import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")
    camera = json.loads(samples(out)["000001_000001"]["camera.json"])
    stored = np.asarray(scene_camera["1"]["cam_R_w2c"]).reshape(3, 3)
    assert np.allclose(np.asarray(camera["cam_R_w2c"]).reshape(3, 3), nearest_rotation(stored), atol=1e-15, rtol=0)
    assert camera["cam_t_w2c"] == scene_camera["1"]["cam_t_w2c"] and camera["cam_K"] == scene_camera["1"]["cam_K"]
    assert read_manifest(out)["import_bop"]["rotations_corrected"] == 3 + 2  # three objects, two cameras
    assert check_dataset(out).ok

    def scale(cam):
        cam["cam_R_w2c"] = [1.1 * v for v in cam["cam_R_w2c"]]
        return cam

    rewrite(out, "000001_000001", "camera.json", scale)
    report = check_dataset(out)
    assert {(f.check, f.key) for f in report.failures} == {("decode", "000001_000001")}, report.text()
    assert "camera.json: cam_R_w2c [" in report.text() and "is not a rotation" in report.text()

    del scene_camera["1"]["cam_t_w2c"]
    cam_path.write_text(json.dumps(scene_camera))
    with pytest.raises(BopFormatError, match=r"scene_camera\.json: image 1: has one of cam_R_w2c / cam_t_w2c"):
        import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "again")


def test_scenes_without_scene_gt_info_import_and_check_without_gt_info(tmp_path):
    write_split(tmp_path / "bop", {1: small_scene(gt_info=False)}, models_eval=False)
    out = import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")
    fields = samples(out)["000001_000000"]
    assert "gt_info.json" not in fields and json.loads(fields["synthgen.json"])["omitted"] == ["gt_info.json"]
    report = check_dataset(out)
    assert report.ok, report.text()
    assert "gt_info" in report.not_applicable and "mask" in report.applied


def test_scenes_of_different_image_sizes_import_and_check(tmp_path):
    half_k = tuple(v * 1.25 if i in (0, 2, 4, 5) else v for i, v in enumerate(QUARTER_K))
    scenes = {1: small_scene(), 2: small_scene(size=(200, 150), K=half_k)}
    write_split(tmp_path / "bop", scenes, models_eval=False)
    out = import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")
    shapes = {k: decode_sample(f, source="x:k", key=k).image.shape for k, f in samples(out).items()}
    assert shapes["000001_000000"] == (120, 160, 3) and shapes["000002_000000"] == (150, 200, 3)
    report = check_dataset(out)
    assert report.ok, report.text()


def test_depth_must_be_a_16_bit_image_and_8_bit_is_named(tmp_path):
    write_split(tmp_path / "bop", {1: small_scene()}, models_eval=False)
    depth = tmp_path / "bop" / "test" / "000001" / "depth" / "000001.png"
    assert Image.open(depth).mode.startswith("I")  # 16-bit, as BOP writes it
    cv2.imwrite(str(depth), np.full((120, 160), 200, np.uint8))
    with pytest.raises(
        BopFormatError, match=r"depth/000001\.png: expected a single-channel 16-bit PNG, got PIL mode L"
    ):
        import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")


def test_models_eval_beside_models_is_copied_and_must_hold_the_same_objects(lmo, lmo_imported, tmp_path):
    import shutil

    assert read_manifest(lmo_imported)["models_eval"] == "models_eval"
    for name in ("models_info.json", "obj_000010.ply"):
        assert (lmo_imported / "models_eval" / name).read_bytes() == (lmo / "models_eval" / name).read_bytes()
    stale = Path(shutil.copytree(lmo_imported, tmp_path / "stale"))
    (stale / "models_eval" / "obj_000005.ply").unlink()
    report = check_dataset(stale)
    assert [f.check for f in report.failures] == ["decode"], report.text()
    assert "models_eval: lists objects [1, 5, 10] (PLY missing for [5])" in report.text()
    write_split(tmp_path / "bop", {1: small_scene()})
    info_path = tmp_path / "bop" / "models_eval" / "models_info.json"
    text = info_path.read_text()
    info = json.loads(text)
    del info["5"]
    info_path.write_text(json.dumps(info))
    with pytest.raises(
        BopFormatError, match=r"models_eval/models_info\.json: lists objects \[1, 10\], .* \[1, 5, 10\]"
    ):
        import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models", tmp_path / "data")
    info_path.write_text(text)  # BOP's evaluation models given as --models: imported as the models, nothing beside
    out = import_bop(tmp_path / "bop" / "test", tmp_path / "bop" / "models_eval", tmp_path / "as_models")
    assert not (out / "models_eval").exists() and read_manifest(out)["models_eval"] is None


# ----------------------------------------------------------------------------- the whole path, as a user runs it


@pytest.mark.slow
def test_lmo_like_split_through_the_cli_check_and_train_eval(lmo, tmp_path, capsys):
    """synthgen import-bop, synthgen check, then python -m train eval (on DATA/models and on models_eval)."""
    from synthgen.cli import main as synthgen
    from train.__main__ import main as train
    from train.run.jobs import TrainJob
    from train.run.loop import train_run
    from train.run.run_folder import TrainSettings

    data = tmp_path / "data"
    assert synthgen(["import-bop", str(lmo / "test"), "--models", str(lmo / "models"), "--out", str(data)]) == 0
    assert synthgen(["check", str(data)]) == 0
    assert ": OK (2 of 2 samples" in capsys.readouterr().out
    run = tmp_path / "run"
    settings = TrainSettings(batch_size=2, num_workers=0, val_every=0, epochs=1, eval_points=200, loss_points=100,
                             augment=False)  # fmt: skip
    # one step: a run folder to evaluate
    train_run(TrainJob(str(data), run, settings=settings), progress=False, log=lambda s: None)
    assert train(["eval", "--run", str(run), "--data", str(data), "--no-progress"]) == 0
    report = json.loads((run / "eval" / "report.json").read_text())
    assert (run / "eval" / "method_tables.txt").is_file() and report
    records = (run / "eval" / "records.csv").read_text().splitlines()
    assert len(records) == 1 + 6  # header + every instance of both images, the hidden one included
    args = ["eval", "--run", str(run), "--data", str(data), "--models", str(data / "models_eval"), "--no-progress",
            "--json", str(tmp_path / "eval_models_eval.json")]  # fmt: skip
    assert train(args) == 0 and (tmp_path / "eval_models_eval.json").is_file()
