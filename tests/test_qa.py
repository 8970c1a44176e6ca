from __future__ import annotations

import dataclasses
import io
import json
import shutil
import tarfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from synthgen.core.geometry import rotation_about_optical_axis
from synthgen.dataset import bop_io
from synthgen.dataset.pipeline import run_render
from synthgen.dataset.shards import ShardWriter, iter_shard
from synthgen.inspect.checks.own_classes import check_translation_bounds
from synthgen.inspect.checks.report import CHECKS
from synthgen.qa import check_dataset  # the public name
from synthgen.scene.config import config_from_record, config_hash, load_scene_config
from synthgen.scene.poses import TranslationBounds

SMOKE = Path(__file__).resolve().parents[1] / "scenes" / "smoke.yaml"
K_SMOKE = ((200.0, 0.0, 79.5), (0.0, 200.0, 59.5), (0.0, 0.0, 1.0))


def smoke_config(**changes):
    cfg = load_scene_config(SMOKE)
    return replace(
        cfg,
        output=replace(cfg.output, images=4, shard_size=2, **changes.pop("output", {})),
        render=replace(cfg.render, renderer="mitsuba"),
        **changes,
    )


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """4 images in 2 shards, with in-plane rotation, shift and intrinsics jitter (all undone by the checks)."""
    cfg = smoke_config()
    cfg = replace(
        cfg,
        augmentation=replace(cfg.augmentation, rotate_deg=20.0, shift_px=6.0),
        camera=replace(cfg.camera, focal_jitter=0.05, principal_jitter_px=3.0),
    )
    out = tmp_path_factory.mktemp("qa") / "data"
    run_render(cfg, out, progress=False)
    return out


@pytest.fixture
def dataset(rendered, tmp_path):
    """A private copy of the rendered dataset, free to corrupt."""
    return Path(shutil.copytree(rendered, tmp_path / "data"))


def read_samples(path: Path) -> list[tuple[str, dict[str, bytes]]]:
    return [(key, {f"{key}.{ext}": data for ext, data in fields.items()}) for key, fields in iter_shard(path)]


def rewrite_shard(root: Path, rel: str, samples: list[tuple[str, dict[str, bytes]]]) -> None:
    """Write a shard's samples anew and record its new size and sha256 (and keys) in the manifest."""
    with ShardWriter(root / rel) as writer:
        for key, members in samples:
            writer.add(key, members)
    manifest = json.loads((root / "dataset.json").read_text())
    manifest["shards"][rel].update(bytes=writer.record.bytes, sha256=writer.record.sha256)
    (root / "dataset.json").write_text(json.dumps(manifest))


def edit_member(root: Path, rel: str, key: str, ext: str, edit) -> None:
    """Replace member KEY.EXT of one shard by edit(parsed JSON), keeping every other member."""
    samples = read_samples(root / rel)
    for k, members in samples:
        if k == key:
            name = f"{key}.{ext}"
            members[name] = json.dumps(edit(json.loads(members[name]))).encode()
    rewrite_shard(root, rel, samples)


def first_key(root: Path, rel: str) -> str:
    return next(iter_shard(root / rel))[0]


# ----------------------------------------------------------------------------- fast


def test_config_from_record_rebuilds_the_config_and_its_hash():
    cfg = smoke_config(output={"splits": (("train", 0.5), ("val", 0.5))})
    recorded = json.loads(json.dumps(dataclasses.asdict(cfg)))
    rebuilt = config_from_record(recorded)
    assert rebuilt == cfg
    assert config_hash(rebuilt) == config_hash(cfg)


def test_config_from_record_names_an_unknown_field():
    recorded = json.loads(json.dumps(dataclasses.asdict(smoke_config())))
    recorded["pose"]["wobble"] = 1
    with pytest.raises(ValueError, match=r"config\.pose.*wobble"):
        config_from_record(recorded)


def test_folder_without_manifest_fails_the_manifest_check(tmp_path):
    report = check_dataset(tmp_path)
    assert not report.ok and report.exit_code == 1
    assert [f.check for f in report.failures] == ["manifest"]
    assert "dataset.json" in report.failures[0].message


def test_box_bounds_are_checked_before_the_in_plane_rotation():
    bounds = TranslationBounds("box", (0.1, 0.2), (-0.01, 0.01), (-0.01, 0.01), K_SMOKE, (160, 120))
    t0 = np.array([0.01, 0.01, 0.15])  # a corner of the box; rotated by 40 degrees it leaves the box
    t = rotation_about_optical_axis(40.0) @ t0
    assert not bounds.contains(t)
    assert check_translation_bounds(bounds, t, np.array(K_SMOKE), 40.0) is None
    message = check_translation_bounds(bounds, t + [0.005, 0.0, 0.0], np.array(K_SMOKE), 40.0)
    assert message is not None and "box" in message


def test_frustum_bounds_use_the_pre_augmentation_camera():
    bounds = TranslationBounds("frustum", (0.1, 0.2), None, None, K_SMOKE, (160, 120))
    K0 = np.array(K_SMOKE)
    t_edge = np.array([(159.0 - 79.5) / 200.0 * 0.15, 0.0, 0.15])  # projects to u = 159 with K0
    assert check_translation_bounds(bounds, t_edge, K0, 0.0) is None
    K_shifted = K0.copy()
    K_shifted[0, 2] += 5.0  # with the principal point 5 px further right the same t projects to u = 164
    assert check_translation_bounds(bounds, t_edge, K_shifted, 0.0) is not None
    assert check_translation_bounds(bounds, np.array([0.0, 0.0, 0.25]), K0, 0.0) is not None


# ----------------------------------------------------------------------------- on a real render


@pytest.mark.slow
def test_clean_dataset_passes_every_check(dataset):
    report = check_dataset(dataset)
    assert report.ok, report.text()
    assert report.exit_code == 0
    assert (report.checked_samples, report.checked_shards, report.total_samples) == (4, 2, 4)
    assert report.text().startswith(f"{dataset}: OK")
    summary = json.loads(json.dumps(report.to_dict()))
    assert summary["ok"] is True and summary["failures"] == [] and summary["checks"] == list(CHECKS)


@pytest.mark.slow
def test_max_samples_limits_the_per_sample_checks_only(dataset):
    (dataset / "shard-000001.tar").write_bytes(b"not a tar")
    report = check_dataset(dataset, max_samples=1)
    assert report.checked_samples == 1 and report.checked_shards == 2
    assert {f.check for f in report.failures} == {"checksum", "decode"}
    assert {f.shard for f in report.failures} == {"shard-000001.tar"}


@pytest.mark.slow
def test_shifted_full_mask_fails_mask_naming_shard_key_and_instance(dataset):
    rel = "shard-000001.tar"
    key = first_key(dataset, rel)

    def shift_first(rles):
        rles["0"] = bop_io.mask_to_rle(np.roll(bop_io.rle_to_mask(rles["0"]), 25, axis=1))
        return rles

    edit_member(dataset, rel, key, "mask.json", shift_first)
    report = check_dataset(dataset)
    assert not report.ok
    assert {(f.shard, f.key, f.instance) for f in report.failures} == {(rel, key, 0)}
    assert "mask" in {f.check for f in report.failures}
    assert {f.check for f in report.failures} <= {"mask", "gt_info"}
    assert f"[mask] {rel} {key} instance 0:" in report.text()


@pytest.mark.slow
def test_cropped_visible_mask_fails_gt_info(dataset):
    rel = "shard-000000.tar"
    key = first_key(dataset, rel)

    def crop_first(rles):
        mask = bop_io.rle_to_mask(rles["0"])
        rows = np.flatnonzero(mask.any(axis=1))
        mask[: rows[len(rows) // 2]] = False
        rles["0"] = bop_io.mask_to_rle(mask)
        return rles

    edit_member(dataset, rel, key, "mask_visib.json", crop_first)
    report = check_dataset(dataset)
    assert [(f.shard, f.key, f.instance, f.check) for f in report.failures] == [(rel, key, 0, "gt_info")]
    assert "px_count_visib" in report.failures[0].message


@pytest.mark.slow
def test_moved_pose_fails_mask_naming_the_key(dataset):
    rel = "shard-000000.tar"
    key = first_key(dataset, rel)

    def move_first(gt):
        gt[0]["cam_t_m2c"][0] += 30.0  # mm
        return gt

    edit_member(dataset, rel, key, "gt.json", move_first)
    report = check_dataset(dataset)
    checks = {f.check for f in report.failures}
    assert "mask" in checks and checks <= {"mask", "in_view", "bounds", "gt_info", "spec"}
    assert {(f.shard, f.key, f.instance) for f in report.failures} == {(rel, key, 0)}


@pytest.mark.slow
def test_changed_shard_bytes_without_manifest_update_fail_checksum(dataset):
    path = dataset / "shard-000000.tar"
    with tarfile.open(path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for info, data in members:
            info.mtime = 1  # same samples, different bytes
            tar.addfile(info, io.BytesIO(data))
    report = check_dataset(dataset)
    assert {f.check for f in report.failures} == {"checksum"}
    assert {f.shard for f in report.failures} == {"shard-000000.tar"}


@pytest.mark.slow
def test_key_duplicated_into_another_shard_fails_key_to_shard(dataset):
    key, members = read_samples(dataset / "shard-000000.tar")[0]
    rewrite_shard(dataset, "shard-000001.tar", [*read_samples(dataset / "shard-000001.tar"), (key, members)])
    report = check_dataset(dataset)
    assert {f.check for f in report.failures} == {"key_to_shard"}
    assert {f.shard for f in report.failures if f.key == key} == {"shard-000000.tar", "shard-000001.tar"}


@pytest.mark.slow
def test_key_missing_from_key_to_shard_fails_key_to_shard(dataset):
    path = dataset / "key_to_shard.json"
    mapping = json.loads(path.read_text())
    key = sorted(mapping)[-1]
    del mapping[key]
    path.write_text(json.dumps(mapping))
    report = check_dataset(dataset)
    assert [(f.check, f.shard, f.key) for f in report.failures] == [("key_to_shard", "shard-000001.tar", key)]


@pytest.mark.slow
def test_incomplete_manifest_fails_manifest(dataset):
    path = dataset / "dataset.json"
    manifest = json.loads(path.read_text())
    manifest["state"] = "incomplete"
    path.write_text(json.dumps(manifest))
    report = check_dataset(dataset)
    assert [f.check for f in report.failures] == ["manifest"]
    assert "'incomplete': incomplete: rerun synthgen render to finish" in report.failures[0].message


@pytest.fixture(scope="module")
def rendered_box(tmp_path_factory):
    """Box-mode poses with in-plane rotation, in train/val splits (one shard each)."""
    cfg = smoke_config(output={"splits": (("train", 0.5), ("val", 0.5))})
    cfg = replace(
        cfg,
        pose=replace(cfg.pose, mode="box", x=(-0.02, 0.02), y=(-0.015, 0.015), z=(0.1, 0.2)),
        augmentation=replace(cfg.augmentation, rotate_deg=40.0),
    )
    out = tmp_path_factory.mktemp("qa_box") / "data"
    run_render(cfg, out, progress=False)
    return out


@pytest.mark.slow
def test_box_mode_dataset_with_splits_passes(rendered_box):
    report = check_dataset(rendered_box)
    assert report.ok, report.text()
    assert (report.checked_samples, report.checked_shards) == (4, 2)


@pytest.mark.slow
def test_pose_outside_the_box_fails_bounds(rendered_box, tmp_path):
    dataset = Path(shutil.copytree(rendered_box, tmp_path / "data"))
    rel = "val/shard-000000.tar"
    key = first_key(dataset, rel)

    def push_out(gt):
        gt[0]["cam_t_m2c"][2] += 150.0  # mm, beyond z max 200 mm whatever the rotation
        return gt

    edit_member(dataset, rel, key, "gt.json", push_out)
    report = check_dataset(dataset)
    bounds = [f for f in report.failures if f.check == "bounds"]
    assert [(f.shard, f.key, f.instance) for f in bounds] == [(rel, key, 0)]


# ----------------------------------------------------------------------------- without a scene config
#
# A bop-webdataset another tool wrote: no dataset.json config, masks from an independent rasteriser
# that samples 4x4 points per pixel and keeps a pixel when coverage >= 0.5 (not our pixel-centre test),
# bboxes in bop_toolkit's calc_2d_bbox convention (w = x_max - x_min, no + 1).

BOX_MM = (40.0, 30.0, 20.0)
FOREIGN_K = np.array([[300.0, 0.0, 63.5], [0.0, 300.0, 47.5], [0.0, 0.0, 1.0]])
FOREIGN_SIZE = (128, 96)  # width, height


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def box_corners_m() -> np.ndarray:
    half = np.array(BOX_MM) / 2000.0
    return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half


def supersampled_box_mask(R: np.ndarray, t: np.ndarray, K: np.ndarray, n: int = 4):
    """The box's silhouette by another method: the convex hull of its projected corners, 4x4 samples
    per pixel, coverage >= 0.5. Returns (mask on the unbounded canvas, (u0, v0) of its [0, 0])."""
    from scipy.spatial import ConvexHull

    cam = box_corners_m() @ R.T + t
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    eq = ConvexHull(uv).equations  # inside: a u + b v + c <= 0 for every facet
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 1
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    us, vs = np.arange(u0, u1 + 1), np.arange(v0, v1 + 1)
    offs = (np.arange(n) + 0.5) / n - 0.5
    su = (us[:, None] + offs[None, :]).reshape(-1)
    sv = (vs[:, None] + offs[None, :]).reshape(-1)
    pu, pv = np.meshgrid(su, sv)
    inside = np.all(eq[:, 0, None, None] * pu + eq[:, 1, None, None] * pv + eq[:, 2, None, None] <= 0, axis=0)
    coverage = inside.reshape(len(vs), n, len(us), n).mean(axis=(1, 3))
    return coverage >= 0.5, (int(u0), int(v0))


def clip_to_image(mask: np.ndarray, origin: tuple[int, int]) -> np.ndarray:
    width, height = FOREIGN_SIZE
    out = np.zeros((height, width), dtype=bool)
    ys, xs = np.nonzero(mask)
    xs, ys = xs + origin[0], ys + origin[1]
    keep = (xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)
    out[ys[keep], xs[keep]] = True
    return out


def bop_bbox(mask: np.ndarray, origin: tuple[int, int] = (0, 0)) -> list[int]:
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return [-1, -1, -1, -1]
    return [int(xs.min()) + origin[0], int(ys.min()) + origin[1], int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def foreign_pose(rng: np.random.Generator, z: float) -> tuple[np.ndarray, np.ndarray]:
    return random_rotation(rng), np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), z])


def write_foreign_dataset(root: Path, manifest: bool = False, masks: bool = True) -> Path:
    """2 shards x 2 samples, 1-2 boxes each (the second in front of the first), plus models/ (mm).

    Without `manifest` the folder has no dataset.json at all; with it, dataset.json has config
    null (as `synthgen import-bop` writes it) and key_to_shard.json is written.
    """
    import trimesh
    from PIL import Image

    from synthgen.dataset.manifest import new_manifest, shard_record, write_key_to_shard, write_manifest

    rng = np.random.default_rng(7)
    (root / "models").mkdir(parents=True)
    trimesh.creation.box(extents=BOX_MM).export(root / "models" / "obj_000001.ply")
    width, height = FOREIGN_SIZE
    shards = {}
    for s in range(2):
        rel = f"shard-{s:06d}.tar"
        keys = []
        with ShardWriter(root / rel) as writer:
            for i in range(2):
                key = f"{s:06d}_{i:06d}"
                keys.append(key)
                poses = [foreign_pose(rng, 0.3)] + ([foreign_pose(rng, 0.22)] if i == 1 else [])
                full = [supersampled_box_mask(R, t, FOREIGN_K) for R, t in poses]
                clipped = [clip_to_image(m, o) for m, o in full]
                visib = [
                    c & ~np.any(clipped[g + 1 :], axis=0) if g + 1 < len(clipped) else c for g, c in enumerate(clipped)
                ]
                gt, gt_info = [], []
                for (R, t), (m, o), c, v in zip(poses, full, clipped, visib, strict=True):
                    cam_R, cam_t = bop_io.pose_to_bop(R, t)
                    gt.append({"obj_id": 1, "cam_R_m2c": cam_R, "cam_t_m2c": cam_t})
                    gt_info.append(
                        {
                            "bbox_obj": bop_bbox(m, o),
                            "bbox_visib": bop_bbox(v),
                            "px_count_all": int(m.sum()),
                            "px_count_valid": int(c.sum()),
                            "px_count_visib": int(v.sum()),
                            "visib_fract": float(v.sum() / m.sum()),
                        }
                    )
                buf = io.BytesIO()
                Image.fromarray(rng.integers(0, 256, (height, width, 3), dtype=np.uint8)).save(buf, format="PNG")
                members = {
                    f"{key}.rgb.png": buf.getvalue(),
                    f"{key}.camera.json": json.dumps(bop_io.camera_to_bop(FOREIGN_K, 1.0)).encode(),
                    f"{key}.gt.json": json.dumps(gt).encode(),
                }
                if masks:
                    members[f"{key}.gt_info.json"] = json.dumps(gt_info).encode()
                    for name, ms in (("mask", clipped), ("mask_visib", visib)):
                        rles = bop_io.rles_to_bop([bop_io.mask_to_rle(m) for m in ms])
                        members[f"{key}.{name}.json"] = json.dumps(rles).encode()
                writer.add(key, members)
        shards[rel] = shard_record(writer.record, s, "", keys)
    if manifest:
        write_key_to_shard(root, "", shards)
        fields = {"config": None, "config_hash": None, "source": "import-bop", "shards": shards, "state": "complete"}
        write_manifest(root, new_manifest(fields))
    return root


def test_our_silhouette_meets_the_foreign_tolerances_on_supersampled_masks():
    """Measure the tolerance: our pixel-centre silhouette of the box against the 4x4-supersampled one."""
    import trimesh

    from synthgen.core.silhouette import silhouette
    from synthgen.inspect.checks.foreign_tolerance import (
        FOREIGN_BBOX_TOL_PX,
        FOREIGN_COUNT_EDGE_FRACTION,
        FOREIGN_COUNT_REL_TOL,
        FOREIGN_MASK_MIN_IOU,
        edge_band,
    )
    from synthgen.inspect.checks.pixels import iou

    mesh = trimesh.creation.box(extents=np.array(BOX_MM) / 1000.0)
    rng = np.random.default_rng(3)
    ious, count_errors, bbox_errors = [], [], []
    for _ in range(40):
        R, t = foreign_pose(rng, float(rng.uniform(0.2, 0.6)))
        theirs, origin = supersampled_box_mask(R, t, FOREIGN_K)
        sil = silhouette(mesh.vertices, mesh.faces, R, t, FOREIGN_K, FOREIGN_SIZE)
        ours = sil.image_mask()
        stored = clip_to_image(theirs, origin)
        ious.append(iou(stored, ours))
        assert not ((stored ^ ours) & ~edge_band(ours, border_is_edge=False)).any()  # differences only at edges
        perimeter = int((edge_band(sil.mask, border_is_edge=True) & sil.mask).sum())
        count_errors.append(abs(int(theirs.sum()) - sil.px_count_all) / perimeter)
        bbox_errors.append(max(abs(a - b) for a, b in zip(bop_bbox(theirs, origin), sil.bbox(), strict=True)))
    # measured (the numbers in synthgen/inspect/qa.py's docstring): IoU 0.971-0.999, count errors
    # up to 1/6 of the perimeter, bbox errors up to 2 px
    assert FOREIGN_MASK_MIN_IOU < min(ious) < 0.98  # the two methods do differ, by less than the tolerance
    assert 0 < max(count_errors) <= FOREIGN_COUNT_EDGE_FRACTION / 2
    assert FOREIGN_COUNT_REL_TOL > 0 and max(bbox_errors) <= FOREIGN_BBOX_TOL_PX


def foreign_check(root: Path, **kwargs):
    report = check_dataset(root, **kwargs)
    return report, {(f.check, f.shard, f.key, f.instance) for f in report.failures}


@pytest.mark.parametrize("manifest", [False, True], ids=["no-dataset-json", "config-null"])
def test_dataset_without_config_passes_with_spec_and_bounds_not_applicable(tmp_path, manifest):
    root = write_foreign_dataset(tmp_path / "data", manifest=manifest)
    report = check_dataset(root, min_in_view=0.5)
    assert report.ok, report.text()
    assert (report.checked_samples, report.total_samples, report.checked_shards) == (4, 4, 2)
    assert {"spec", "bounds"} <= set(report.not_applicable)
    assert {"decode", "mask", "gt_info", "in_view", "key_to_shard"} <= set(report.applied)
    assert ("checksum" in report.not_applicable) is (not manifest)
    text = report.text()
    assert text.startswith(f"{root}: OK") and "not applicable: spec" in text and "not applicable: bounds" in text
    summary = json.loads(json.dumps(report.to_dict()))
    assert summary["ok"] and "spec" in summary["not_applicable"] and "spec" not in summary["checks"]


def test_dataset_without_config_and_min_in_view_skips_in_view(tmp_path):
    report = check_dataset(write_foreign_dataset(tmp_path / "data"))
    assert report.ok, report.text()
    assert "in_view" in report.not_applicable


def test_min_in_view_fails_truncated_instances(tmp_path):
    root = write_foreign_dataset(tmp_path / "data")
    report = check_dataset(root, min_in_view=1.0)
    assert report.failures and {f.check for f in report.failures} == {"in_view"}, report.text()


def test_dataset_without_masks_checks_what_is_there(tmp_path):
    report = check_dataset(write_foreign_dataset(tmp_path / "data", masks=False))
    assert report.ok, report.text()
    assert {"mask", "gt_info"} <= set(report.not_applicable) and "decode" in report.applied


def edit_foreign(root: Path, rel: str, key: str, ext: str, edit) -> None:
    samples = read_samples(root / rel)
    for k, members in samples:
        if k == key:
            members[f"{key}.{ext}"] = json.dumps(edit(json.loads(members[f"{key}.{ext}"]))).encode()
    with ShardWriter(root / rel) as writer:
        for k, members in samples:
            writer.add(k, members)


def test_dataset_without_config_fails_a_shifted_mask_naming_key_and_instance(tmp_path):
    root = write_foreign_dataset(tmp_path / "data")
    rel, key = "shard-000001.tar", "000001_000001"

    def shift(rles):
        rles["1"] = bop_io.mask_to_rle(np.roll(bop_io.rle_to_mask(rles["1"]), 4, axis=1))
        return rles

    edit_foreign(root, rel, key, "mask.json", shift)
    report, where = foreign_check(root)
    assert ("mask", rel, key, 1) in where, report.text()
    assert {(s, k, i) for _, s, k, i in where} == {(rel, key, 1)}
    assert f"[mask] {rel} {key} instance 1:" in report.text()


@pytest.mark.parametrize(("field", "factor"), [("px_count_visib", 0.9), ("px_count_all", 1.3)])
def test_dataset_without_config_fails_a_wrong_gt_info_count(tmp_path, field, factor):
    root = write_foreign_dataset(tmp_path / "data")
    rel, key = "shard-000000.tar", "000000_000001"

    def bump(infos):
        infos[0][field] = int(infos[0][field] * factor)
        return infos

    edit_foreign(root, rel, key, "gt_info.json", bump)
    report, where = foreign_check(root)
    assert where == {("gt_info", rel, key, 0)}, report.text()
    assert field in report.text()


def test_dataset_without_config_fails_a_pose_that_is_no_rotation(tmp_path):
    root = write_foreign_dataset(tmp_path / "data")
    rel, key = "shard-000000.tar", "000000_000000"

    def scale(gt):
        gt[0]["cam_R_m2c"] = [v * 1.01 for v in gt[0]["cam_R_m2c"]]
        return gt

    edit_foreign(root, rel, key, "gt.json", scale)
    report, where = foreign_check(root)
    assert ("decode", rel, key, 0) in where and "not a rotation" in report.text()


def test_dataset_without_config_names_a_missing_model(tmp_path):
    root = write_foreign_dataset(tmp_path / "data")
    (root / "models" / "obj_000001.ply").unlink()
    report = check_dataset(root)
    assert {f.check for f in report.failures} == {"decode"}
    assert "obj_000001.ply" in report.failures[0].message


@pytest.mark.slow
def test_import_bop_of_an_export_bop_split_passes_with_config_checks_not_applicable(rendered, tmp_path):
    """Our render -> BOP scenewise (export-bop) -> shards again (import-bop): no scene config survives the trip."""
    from synthgen.dataset.bop_convert import export_bop, import_bop

    bop = export_bop(rendered, tmp_path / "bop")
    back = import_bop(bop, bop / "models", tmp_path / "imported", shard_size=3)
    report = check_dataset(back)
    assert report.ok, report.text()
    assert report.checked_samples == 4
    assert {"spec", "bounds"} <= set(report.not_applicable)
    assert {"decode", "mask", "gt_info"} <= set(report.applied)
    assert "not applicable: spec" in report.text()
