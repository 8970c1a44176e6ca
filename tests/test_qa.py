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
from synthgen.dataset.pipeline import config_hash, run_render
from synthgen.dataset.shards import ShardWriter, iter_shard
from synthgen.inspect.qa import CHECKS, check_translation_bounds, config_from_manifest
from synthgen.qa import check_dataset  # the public name
from synthgen.scene.config import load_scene_config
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


def test_config_from_manifest_rebuilds_the_config_and_its_hash():
    cfg = smoke_config(output={"splits": (("train", 0.5), ("val", 0.5))})
    recorded = json.loads(json.dumps(dataclasses.asdict(cfg)))
    rebuilt = config_from_manifest(recorded)
    assert rebuilt == cfg
    assert config_hash(rebuilt) == config_hash(cfg)


def test_config_from_manifest_names_an_unknown_field():
    recorded = json.loads(json.dumps(dataclasses.asdict(smoke_config())))
    recorded["pose"]["wobble"] = 1
    with pytest.raises(ValueError, match=r"config\.pose.*wobble"):
        config_from_manifest(recorded)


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
