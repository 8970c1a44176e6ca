from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from PIL import Image

from synthgen.dataset import bop_io
from synthgen.dataset.bop_convert import BopFormatError, export_bop, import_bop
from synthgen.dataset.manifest import FORMAT_VERSION
from synthgen.dataset.shards import ShardWriter, decode_sample, iter_shard, sha256_file

H, W = 24, 32
# scene id -> (image ids, rgb extension); non-contiguous ids check that ids are kept, not renumbered
SCENES = {0: ((0, 3), "png"), 7: ((1, 2), "jpg")}
OBJ_IDS = (1, 2)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def png_bytes(arr: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", arr)
    assert ok
    return buf.tobytes()


def write_bop_split(root: Path, seed: int = 0) -> tuple[Path, Path]:
    """A hand-made BOP dataset: ROOT/models/ and ROOT/train/ with 2 scenes x 2 images, 1-2 objects each.

    Instance 1 (a rectangle drawn over instance 0) occludes it, so mask_visib != mask.
    """
    rng = np.random.default_rng(seed)
    models = root / "models"
    models.mkdir(parents=True)
    info = {}
    for obj_id in OBJ_IDS:
        mesh = trimesh.creation.box(extents=(20.0 * obj_id, 30.0, 40.0))  # mm
        mesh.export(models / f"obj_{obj_id:06d}.ply")
        lo, size = mesh.bounds[0], mesh.extents
        info[str(obj_id)] = {
            "diameter": float(np.linalg.norm(size)),
            **{f"min_{a}": float(v) for a, v in zip("xyz", lo, strict=True)},
            **{f"size_{a}": float(v) for a, v in zip("xyz", size, strict=True)},
        }
    (models / "models_info.json").write_text(json.dumps(info, indent=2))

    split = root / "train"
    for scene_id, (im_ids, ext) in SCENES.items():
        scene = split / f"{scene_id:06d}"
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (scene / sub).mkdir(parents=True)
        scene_gt, scene_camera, scene_gt_info = {}, {}, {}
        for im_id in im_ids:
            n = 1 if (scene_id + im_id) % 2 else 2
            image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            Image.fromarray(image).save(scene / "rgb" / f"{im_id:06d}.{ext}")
            depth = rng.integers(0, 20000, (H, W), dtype=np.uint16)
            cv2.imwrite(str(scene / "depth" / f"{im_id:06d}.png"), depth)
            camera = {
                "cam_K": [float(rng.uniform(30, 50)), 0.0, 15.5, 0.0, float(rng.uniform(30, 50)), 11.5, 0.0, 0.0, 1.0],
                "depth_scale": 0.1,
            }
            if scene_id == 7:  # BOP real scenes also carry the camera pose; it must travel along
                camera["cam_R_w2c"] = random_rotation(rng).reshape(-1).tolist()
                camera["cam_t_w2c"] = rng.uniform(-300, 300, 3).tolist()
            scene_camera[str(im_id)] = camera
            masks = []
            for g in range(n):
                full = np.zeros((H, W), bool)
                y, x = rng.integers(0, H // 2), rng.integers(0, W // 2)
                full[y : y + 8 + 3 * g, x : x + 10 + 2 * g] = True
                masks.append(full)
            gts, infos = [], []
            for g, full in enumerate(masks):
                visib = full & ~np.any(masks[g + 1 :], axis=0) if g + 1 < n else full
                Image.fromarray(np.where(full, 255, 0).astype(np.uint8)).save(
                    scene / "mask" / f"{im_id:06d}_{g:06d}.png"
                )
                Image.fromarray(np.where(visib, 255, 0).astype(np.uint8)).save(
                    scene / "mask_visib" / f"{im_id:06d}_{g:06d}.png"
                )
                R = random_rotation(rng)
                t = rng.uniform([-100, -100, 300], [100, 100, 1500])  # mm
                gts.append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": OBJ_IDS[g]})
                infos.append({
                    "bbox_obj": bbox(full), "bbox_visib": bbox(visib), "px_count_all": int(full.sum()),
                    "px_count_valid": int((full & (depth > 0)).sum()), "px_count_visib": int(visib.sum()),
                    "visib_fract": float(visib.sum() / full.sum()),
                })  # fmt: skip
            scene_gt[str(im_id)], scene_gt_info[str(im_id)] = gts, infos
        for name, table in (("scene_gt", scene_gt), ("scene_camera", scene_camera), ("scene_gt_info", scene_gt_info)):
            (scene / f"{name}.json").write_text(json.dumps(table, indent=2))
    return split, models


def load(path: Path) -> dict:
    return json.loads(path.read_text())


def read_png(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def all_samples(dataset: Path) -> dict[str, dict[str, bytes]]:
    manifest = load(dataset / "dataset.json")
    return {key: fields for rel in manifest["shards"] for key, fields in iter_shard(dataset / rel)}


@pytest.fixture
def bop(tmp_path: Path) -> tuple[Path, Path]:
    return write_bop_split(tmp_path / "bop")


@pytest.fixture
def imported(bop, tmp_path: Path) -> Path:
    split, models = bop
    return import_bop(split, models, tmp_path / "ds", shard_size=3)


# ----------------------------------------------------------------------------- import


def test_imported_samples_decode_to_the_bop_poses_cameras_depth_and_masks(bop, imported):
    split, _ = bop
    samples = all_samples(imported)
    assert sorted(samples) == [f"{s:06d}_{i:06d}" for s, (ids, _) in SCENES.items() for i in ids]
    for scene_id, (im_ids, ext) in SCENES.items():
        scene = split / f"{scene_id:06d}"
        scene_gt, scene_camera = load(scene / "scene_gt.json"), load(scene / "scene_camera.json")
        for im_id in im_ids:
            key = f"{scene_id:06d}_{im_id:06d}"
            fields = samples[key]
            assert fields[f"rgb.{ext}"] == (scene / "rgb" / f"{im_id:06d}.{ext}").read_bytes()
            sample = decode_sample(fields, key=key)
            gt = scene_gt[str(im_id)]
            assert sample.obj_ids == [g["obj_id"] for g in gt]
            for (R, t_m), g in zip(sample.poses, gt, strict=True):
                np.testing.assert_allclose(R.reshape(-1), g["cam_R_m2c"], rtol=0, atol=1e-12)
                np.testing.assert_allclose(t_m * bop_io.MM_PER_M, g["cam_t_m2c"], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(sample.K.reshape(-1), scene_camera[str(im_id)]["cam_K"])
            assert sample.depth_scale == scene_camera[str(im_id)]["depth_scale"]
            depth_png = read_png(scene / "depth" / f"{im_id:06d}.png")
            np.testing.assert_allclose(sample.depth, depth_png * 0.1 / 1000, rtol=1e-6)
            for kind, masks in (("mask", sample.masks), ("mask_visib", sample.masks_visib)):
                assert len(masks) == len(gt)
                for g, mask in enumerate(masks):
                    np.testing.assert_array_equal(mask, read_png(scene / kind / f"{im_id:06d}_{g:06d}.png") > 0)
            assert sample.gt_info == load(scene / "scene_gt_info.json")[str(im_id)]
            assert sample.synthgen == {"source": "bop", "scene_id": scene_id, "im_id": im_id, "omitted": []}


def test_import_writes_a_complete_manifest_key_to_shard_and_models(bop, imported):
    _, models = bop
    manifest = load(imported / "dataset.json")
    assert manifest["format"] == "synthgen-bop-webdataset" and manifest["format_version"] == FORMAT_VERSION == 2
    assert manifest["config"] is None and manifest["source"] == "import-bop"
    assert manifest["state"] == "complete"
    assert manifest["classes"] == ["obj_000001", "obj_000002"]
    assert manifest["images"] == 4
    assert sorted(manifest["shards"]) == ["shard-000000.tar", "shard-000001.tar"]  # 4 images, shard_size 3
    key_to_shard = load(imported / "key_to_shard.json")
    for rel, record in manifest["shards"].items():
        assert record["sha256"] == sha256_file(imported / rel)
        assert record["bytes"] == (imported / rel).stat().st_size
        assert record["samples"] == len(record["keys"]) == len(list(iter_shard(imported / rel)))
        assert all(key_to_shard[k] == record["shard_index"] for k in record["keys"])
    assert len(key_to_shard) == 4
    for f in models.iterdir():
        assert (imported / "models" / f.name).read_bytes() == f.read_bytes()


def test_import_into_a_split_puts_shards_and_key_to_shard_in_its_folder(bop, tmp_path):
    split, models = bop
    out = import_bop(split, models, tmp_path / "ds", split="train_pbr")
    manifest = load(out / "dataset.json")
    assert list(manifest["shards"]) == ["train_pbr/shard-000000.tar"]
    assert manifest["shards"]["train_pbr/shard-000000.tar"]["split"] == "train_pbr"
    assert len(load(out / "train_pbr" / "key_to_shard.json")) == 4


def test_split_without_masks_or_gt_info_omits_those_members_and_says_so(bop, tmp_path):
    split, models = bop
    for scene in split.iterdir():
        shutil.rmtree(scene / "mask")
        shutil.rmtree(scene / "mask_visib")
        (scene / "scene_gt_info.json").unlink()
    out = import_bop(split, models, tmp_path / "ds")
    for fields in all_samples(out).values():
        assert not {"mask.json", "mask_visib.json", "gt_info.json"} & set(fields)
        ours = json.loads(fields["synthgen.json"])
        assert ours["omitted"] == ["gt_info.json", "mask.json", "mask_visib.json"]


# ----------------------------------------------------------------------------- import errors


def test_missing_scene_gt_json_is_named(bop, tmp_path):
    split, models = bop
    (split / "000007" / "scene_gt.json").unlink()
    with pytest.raises(BopFormatError, match=r"000007/scene_gt\.json: missing"):
        import_bop(split, models, tmp_path / "ds")
    assert not (tmp_path / "ds").exists()  # checked before anything is written


def test_rgb_image_referenced_but_missing_is_named(bop, tmp_path):
    split, models = bop
    (split / "000000" / "rgb" / "000003.png").unlink()
    with pytest.raises(BopFormatError, match=r"000000/rgb/000003\.png: missing \(image 3 is in scene_gt\.json\)"):
        import_bop(split, models, tmp_path / "ds")


def test_mask_count_that_disagrees_with_scene_gt_is_named(bop, tmp_path):
    split, models = bop
    scene = split / "000000"
    n = len(load(scene / "scene_gt.json")["0"])
    (scene / "mask_visib" / f"000000_{n - 1:06d}.png").unlink()
    with pytest.raises(BopFormatError, match=rf"000000/mask_visib: image 0 has masks for instances .* has {n}"):
        import_bop(split, models, tmp_path / "ds")


def test_gt_info_count_that_disagrees_with_scene_gt_is_named(bop, tmp_path):
    split, models = bop
    path = split / "000007" / "scene_gt_info.json"
    table = load(path)
    table["1"].append(table["1"][0])
    path.write_text(json.dumps(table))
    with pytest.raises(BopFormatError, match=r"scene_gt_info\.json: image 1 has \d instances, scene_gt\.json has"):
        import_bop(split, models, tmp_path / "ds")


def test_obj_id_without_a_model_is_named(bop, tmp_path):
    split, models = bop
    (models / "obj_000002.ply").unlink()
    with pytest.raises(BopFormatError, match=r"obj_000002\.ply: missing \(models_info\.json lists object 2\)"):
        import_bop(split, models, tmp_path / "ds")


def test_import_refuses_a_folder_that_already_holds_a_dataset(bop, imported):
    split, models = bop
    with pytest.raises(BopFormatError, match="already holds a dataset"):
        import_bop(split, models, imported)


# ----------------------------------------------------------------------------- export


def test_export_after_import_restores_scene_files_rgb_bytes_depth_and_masks(bop, imported, tmp_path):
    split, models = bop
    out = export_bop(imported, tmp_path / "exported")
    assert sorted(p.name for p in out.iterdir()) == ["000000", "000007", "models"]
    for scene_id, (im_ids, ext) in SCENES.items():
        orig, back = split / f"{scene_id:06d}", out / f"{scene_id:06d}"
        for name in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"):
            assert load(back / name) == load(orig / name), name  # floats are written with repr: exact
        for im_id in im_ids:
            stem = f"{im_id:06d}"
            assert (back / "rgb" / f"{stem}.{ext}").read_bytes() == (orig / "rgb" / f"{stem}.{ext}").read_bytes()
            assert (back / "depth" / f"{stem}.png").read_bytes() == (orig / "depth" / f"{stem}.png").read_bytes()
        for kind in ("mask", "mask_visib"):
            names = sorted(p.name for p in (orig / kind).iterdir())
            assert sorted(p.name for p in (back / kind).iterdir()) == names
            for name in names:
                exported = read_png(back / kind / name)
                assert exported.dtype == np.uint8 and set(np.unique(exported)) <= {0, 255}
                np.testing.assert_array_equal(exported, read_png(orig / kind / name))
    for f in models.iterdir():
        assert (out / "models" / f.name).read_bytes() == f.read_bytes()
    # and the export is itself an importable BOP split
    again = import_bop(out, out / "models", tmp_path / "again")
    assert all_samples(again).keys() == all_samples(imported).keys()


def test_export_puts_each_rendered_shard_in_a_scene_of_its_shard_index(imported, tmp_path):
    """Samples without a BOP origin (as rendered): scene = shard_index, im_id = position in the shard."""
    rendered = tmp_path / "rendered"
    (rendered / "val").mkdir(parents=True)
    shutil.copytree(imported / "models", rendered / "models")
    manifest = load(imported / "dataset.json")
    shards = {}
    for index, (rel, record) in enumerate(sorted(manifest["shards"].items())):
        new_index = 5 + index  # global shard indices need not start at 0 within a split
        name = f"shard-{index:06d}.tar"
        with ShardWriter(rendered / "val" / name) as writer:
            for j, (_, fields) in enumerate(iter_shard(imported / rel)):
                key = f"{new_index:06d}_{j:06d}"
                members = {f"{key}.{ext}": data for ext, data in fields.items() if ext != "synthgen.json"}
                members[f"{key}.synthgen.json"] = json.dumps({"render": {"renderer": "test"}}).encode()
                writer.add(key, members)
            rec = writer.close()
        shards[f"val/{name}"] = {**record, "sha256": rec.sha256, "bytes": rec.bytes, "shard_index": new_index,
                                 "split": "val", "name": name}  # fmt: skip
    (rendered / "dataset.json").write_text(json.dumps({**manifest, "shards": shards, "source": None}))

    out = export_bop(rendered, tmp_path / "exported")
    assert sorted(p.name for p in (out / "val").iterdir()) == ["000005", "000006"]
    assert sorted(load(out / "val" / "000005" / "scene_gt.json")) == ["0", "1", "2"]  # shard_size 3
    assert sorted(load(out / "val" / "000006" / "scene_gt.json")) == ["0"]
    first = json.loads(next(iter_shard(imported / "shard-000000.tar"))[1]["gt.json"])
    assert load(out / "val" / "000005" / "scene_gt.json")["0"] == first


def test_export_refuses_a_shard_whose_sha256_differs_from_the_manifest(imported, tmp_path):
    shard = imported / "shard-000001.tar"
    data = bytearray(shard.read_bytes())
    data[600] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(BopFormatError, match=r"shard-000001\.tar: sha256 differs"):
        export_bop(imported, tmp_path / "exported")
    assert not (tmp_path / "exported").exists()
    assert not list(tmp_path.glob(".exported.tmp-*"))


def test_export_refuses_a_folder_that_is_not_empty(imported, tmp_path):
    (tmp_path / "exported").mkdir()
    (tmp_path / "exported" / "keep.txt").write_text("mine")
    with pytest.raises(BopFormatError, match="exists and is not empty"):
        export_bop(imported, tmp_path / "exported")


def test_export_of_masks_stored_as_rle_writes_0_255_pngs(imported, tmp_path):
    out = export_bop(imported, tmp_path / "exported")
    fields = all_samples(imported)["000007_000001"]
    rles = json.loads(fields["mask_visib.json"])
    assert list(rles) == ["0", "1"]  # BOP's mask file: {instance index in gt.json: RLE}
    for g, rle in enumerate(rles.values()):
        png = np.asarray(Image.open(io.BytesIO((out / "000007" / "mask_visib" / f"000001_{g:06d}.png").read_bytes())))
        np.testing.assert_array_equal(png, np.where(bop_io.rle_to_mask(rle), 255, 0))


def test_export_reads_format_version_1_list_masks(bop, imported, tmp_path):
    """A dataset written before format_version 2 (mask files as bare lists) exports the same masks."""
    split, _ = bop
    old = tmp_path / "old"
    shutil.copytree(imported / "models", old / "models")
    manifest = load(imported / "dataset.json")
    for rel, record in manifest["shards"].items():
        with ShardWriter(old / rel) as writer:
            for key, fields in iter_shard(imported / rel):
                members = {f"{key}.{ext}": data for ext, data in fields.items()}
                for kind in ("mask", "mask_visib"):
                    as_dict = json.loads(fields[f"{kind}.json"])
                    assert list(as_dict) == [str(i) for i in range(len(as_dict))]
                    members[f"{key}.{kind}.json"] = json.dumps(list(as_dict.values())).encode()
                writer.add(key, members)
        rec = writer.record
        record.update(sha256=rec.sha256, bytes=rec.bytes)
    (old / "dataset.json").write_text(json.dumps({**manifest, "format_version": 1}))
    assert isinstance(json.loads(next(iter_shard(old / "shard-000000.tar"))[1]["mask.json"]), list)

    out = export_bop(old, tmp_path / "exported")
    for scene_id in SCENES:
        for kind in ("mask", "mask_visib"):
            names = sorted(p.name for p in (split / f"{scene_id:06d}" / kind).iterdir())
            assert sorted(p.name for p in (out / f"{scene_id:06d}" / kind).iterdir()) == names
            for name in names:
                exported = read_png(out / f"{scene_id:06d}" / kind / name)
                np.testing.assert_array_equal(exported, read_png(split / f"{scene_id:06d}" / kind / name))


def test_export_names_a_mask_file_whose_keys_skip_an_instance(imported, tmp_path):
    manifest = load(imported / "dataset.json")
    rel = "shard-000000.tar"
    samples = list(iter_shard(imported / rel))
    key = next(k for k, f in samples if len(json.loads(f["gt.json"])) == 2)
    with ShardWriter(imported / rel) as writer:
        for k, f in samples:
            members = {f"{k}.{ext}": data for ext, data in f.items()}
            if k == key:
                rles = json.loads(f["mask.json"])
                members[f"{k}.mask.json"] = json.dumps({"0": rles["0"], "5": rles["1"]}).encode()
            writer.add(k, members)
    manifest["shards"][rel]["sha256"] = writer.record.sha256
    (imported / "dataset.json").write_text(json.dumps(manifest))
    with pytest.raises(BopFormatError, match=rf"shard-000000.tar:{key}: mask.json: instance keys must be the indices"):
        export_bop(imported, tmp_path / "exported")
