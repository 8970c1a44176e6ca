"""synthgen export-coco: a tiny hand-made dataset -> COCO JSON, read back with pycocotools."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from sample_factory import sample_from_masks

from synthgen.cli import main
from synthgen.dataset.coco import export_coco, images_dir_for, mask_to_coco_rle
from synthgen.dataset.shards import ShardWriter, iter_shard, read_shard, sample_members
from synthgen.finish.produce import Sample

H, W = 24, 32
K = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])


def make_sample(seed: int, third_name: str = "die") -> Sample:
    """Three boxes: a die, a lion partly over it, and a second die wholly hidden behind the lion."""
    rng = np.random.default_rng(seed)
    full_1 = np.zeros((H, W), bool)
    full_1[3:15, 2 + seed % 4 : 20] = True
    full_2 = np.zeros((H, W), bool)
    full_2[10:22, 12:30] = True
    full_3 = np.zeros((H, W), bool)
    full_3[14:18, 20:25] = True  # inside full_2: not visible at all
    ids = np.zeros((H, W), np.uint16)
    ids[full_3] = 3
    ids[full_1] = 1
    ids[full_2] = 2
    depth = np.where(ids > 0, 0.5, 0.0)
    classes = [("die", 1), ("lion_parent", 9), (third_name, 1)]
    return sample_from_masks(rng, [full_1, full_2, full_3], classes, ids, depth, K, seed)


def write_dataset(root: Path, third_name: str = "die") -> dict[str, Sample]:
    """train/shard-000000.tar (PNG, 2 samples), val/shard-000000.tar (JPEG, 1 sample), models_info with obj 5 too."""
    samples = {}
    for split, image_format, seeds in (("train", "png", (0, 1)), ("val", "jpg", (2,))):
        (root / split).mkdir(parents=True)
        with ShardWriter(root / split / "shard-000000.tar") as writer:
            for seed in seeds:
                key = f"{seed:06d}_000000"
                sample = make_sample(seed, third_name if seed == 1 else "die")
                writer.add(key, sample_members(key, sample, image_format=image_format, depth=False))
                samples[key] = sample
    (root / "models").mkdir()
    info = {"diameter": 25.0, "min_x": -8.0, "min_y": -8.0, "min_z": -8.0, "size_x": 16.0, "size_y": 16.0}
    (root / "models" / "models_info.json").write_text(json.dumps({str(i): info for i in (1, 5, 9)}))
    return samples


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("coco")
    samples = write_dataset(root / "data")
    summary = export_coco(root / "data", root / "out" / "all.json")
    return root, samples, summary


def test_categories_are_bop_obj_ids_with_class_names(exported):
    _, _, summary = exported
    coco = COCO(str(summary.json_path))
    cats = {c["id"]: c["name"] for c in coco.loadCats(coco.getCatIds())}
    assert cats == {1: "die", 5: "obj_000005", 9: "lion_parent"}  # 5: in models_info, in no image
    assert summary.categories == 3


def test_images_are_the_shard_members_beside_the_json(exported):
    root, samples, summary = exported
    coco = COCO(str(summary.json_path))
    assert summary.images_dir == images_dir_for(summary.json_path) == root / "out" / "all_images"
    images = coco.loadImgs(coco.getImgIds())
    assert len(images) == len(samples) == 3 and len({im["id"] for im in images}) == 3
    members = {}
    for split in ("train", "val"):
        for key, fields in iter_shard(root / "data" / split / "shard-000000.tar"):
            members[key] = fields["rgb.png"] if "rgb.png" in fields else fields["rgb.jpg"]
    for im in images:
        path = summary.json_path.parent / im["file_name"]
        assert path.is_file(), im
        key = path.stem
        assert path.read_bytes() == members[key]  # unchanged bytes, not re-encoded
        assert path.suffix == (".jpg" if key == "000002_000000" else ".png")
        assert (im["width"], im["height"]) == (W, H)


def test_ann_to_mask_bbox_and_area_match_the_stored_visible_masks(exported):
    root, samples, summary = exported
    coco = COCO(str(summary.json_path))
    decoded = {}
    for split in ("train", "val"):
        decoded.update({s.key: s for s in read_shard(root / "data" / split / "shard-000000.tar")})
    by_file = {Path(im["file_name"]).stem: im["id"] for im in coco.loadImgs(coco.getImgIds())}
    checked = 0
    for key, sample in samples.items():
        anns = coco.loadAnns(coco.getAnnIds(imgIds=[by_file[key]]))
        # the third instance is wholly hidden: no annotation for it
        assert [a["category_id"] for a in anns] == [1, 9]
        for ann, annotation, stored, info in zip(
            anns, sample.annotations, decoded[key].masks_visib, decoded[key].gt_info, strict=False
        ):
            mask = coco.annToMask(ann).astype(bool)
            assert np.array_equal(mask, annotation.mask_visib) and np.array_equal(mask, stored)
            assert ann["bbox"] == list(info["bbox_visib"]) == list(annotation.bbox_visib)
            assert ann["bbox"] == mask_utils.toBbox(ann["segmentation"]).astype(int).tolist()
            assert ann["area"] == int(stored.sum()) == int(mask_utils.area(ann["segmentation"]))
            assert ann["iscrowd"] == 0 and isinstance(ann["segmentation"]["counts"], str)
            checked += 1
    assert checked == summary.annotations == 6
    assert sorted(a["id"] for a in coco.dataset["annotations"]) == list(range(1, 7))


def test_load_res_reads_the_segmentations_as_detections(exported):
    _, _, summary = exported
    coco = COCO(str(summary.json_path))
    dets = [{**a, "score": 0.9} for a in coco.dataset["annotations"]]
    for d in dets:
        del d["id"], d["area"], d["bbox"]  # with a bbox, loadRes takes area = w * h instead
    res = coco.loadRes(dets)
    for ann in res.dataset["annotations"]:
        assert ann["area"] == pytest.approx(coco.anns[ann["id"]]["area"])
        assert ann["bbox"] == pytest.approx(coco.anns[ann["id"]]["bbox"])


def test_mask_to_coco_rle_round_trips_an_odd_mask():
    mask = np.random.default_rng(3).random((7, 5)) > 0.5
    rle = mask_to_coco_rle(mask)
    assert rle["size"] == [7, 5] and isinstance(rle["counts"], str)
    back = mask_utils.decode({"size": rle["size"], "counts": rle["counts"].encode("ascii")})
    assert np.array_equal(back.astype(bool), mask)


def test_split_exports_only_that_split(exported, tmp_path):
    root, _, _ = exported
    summary = export_coco(root / "data", tmp_path / "val.json", split="val")
    coco = json.loads((tmp_path / "val.json").read_text())
    assert [im["file_name"] for im in coco["images"]] == ["val_images/000002_000000.jpg"]
    assert summary.images == 1 and summary.annotations == 2
    assert sorted(p.name for p in (tmp_path / "val_images").iterdir()) == ["000002_000000.jpg"]


def test_cli_writes_the_json_and_exits_0(exported, tmp_path, capsys):
    root, _, _ = exported
    out = tmp_path / "cli" / "train.json"
    assert main(["export-coco", str(root / "data"), "--out", str(out), "--split", "train"]) == 0
    assert out.is_file() and len(json.loads(out.read_text())["images"]) == 2
    assert "2 images, 4 annotations, 3 categories" in capsys.readouterr().out


def test_folder_without_shards_is_a_clear_one_line_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["export-coco", str(tmp_path / "empty"), "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "empty") in err and "shard-*.tar" in err and "Traceback" not in err
    assert not (tmp_path / "x.json").exists()


def test_out_must_be_a_json_file(exported, tmp_path):
    root, _, _ = exported
    with pytest.raises(ValueError, match=r"--out .*out\.txt: expected a \.json file"):
        export_coco(root / "data", tmp_path / "out.txt")


def test_one_obj_id_with_two_class_names_is_refused(tmp_path):
    write_dataset(tmp_path / "data", third_name="cube")
    with pytest.raises(ValueError, match=r"000001_000000: synthgen.json: class_names: obj_id 1 is 'cube'"):
        export_coco(tmp_path / "data", tmp_path / "out.json")
    assert not (tmp_path / "out.json").exists()
