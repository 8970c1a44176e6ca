from __future__ import annotations

import dataclasses
import io
import json
import os
import tarfile
from fnmatch import fnmatch
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from sample_factory import sample_from_masks

from synthgen.core.files import TEMP_GLOB
from synthgen.dataset import bop_io
from synthgen.dataset.shards import (
    MEMBER_ORDER,
    DecodedSample,
    ShardError,
    ShardWriter,
    decode_sample,
    iter_shard,
    read_shard,
    sample_members,
    sha256_file,
)
from synthgen.finish.produce import Sample

H, W = 24, 32
K = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])
FIELDS_JPG = ["rgb.jpg", "depth.png", "camera.json", "gt.json", "gt_info.json", "mask.json", "mask_visib.json",
              "synthgen.json"]  # fmt: skip


def make_sample(seed: int) -> Sample:
    """Two boxes on a noise image: instance 2 (a "lion") partly covers instance 1 (a "die")."""
    rng = np.random.default_rng(seed)
    full_1 = np.zeros((H, W), bool)
    full_1[3:15, 2 + seed % 4 : 20] = True
    full_2 = np.zeros((H, W), bool)
    full_2[10:22, 12:30] = True
    ids = np.zeros((H, W), np.uint16)
    ids[full_1] = 1
    ids[full_2] = 2
    depth = np.where(ids == 1, 1.25, 0.0) + np.where(ids == 2, rng.uniform(0.3, 0.9, (H, W)), 0.0)
    return sample_from_masks(
        rng, [full_1, full_2], [("die", 1), ("lion_parent", 9)], ids, depth, K, seed, numpy_scalars=True,
        render_info={"renderer": "test", "samples": np.int32(4)}, background_skipped=seed == 1,
    )  # fmt: skip


def key_of(shard: int, index: int) -> str:
    return f"{shard:06d}_{index:06d}"


def write_shards(folder: Path, per_shard: int = 3, shards: int = 2, **member_args) -> tuple[list[Path], dict]:
    """Shards shard-000000.tar ... of `per_shard` samples each; returns paths and {key: Sample}."""
    folder.mkdir(parents=True, exist_ok=True)
    paths, samples = [], {}
    for s in range(shards):
        path = folder / f"shard-{s:06d}.tar"
        with ShardWriter(path) as writer:
            for j in range(per_shard):
                key, sample = key_of(s, j), make_sample(s * per_shard + j)
                writer.add(key, sample_members(key, sample, **member_args))
                samples[key] = sample
        paths.append(path)
    return paths, samples


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return write_shards(tmp_path_factory.mktemp("shards"))


# ----------------------------------------------------------------------------- on-disk layout


def test_shard_members_are_named_exactly_as_bop_webdataset(shards):
    paths, _ = shards
    for s, path in enumerate(paths):
        with tarfile.open(path) as tar:
            names = tar.getnames()
            infos = tar.getmembers()
        assert names == [f"{key_of(s, j)}.{field}" for j in range(3) for field in FIELDS_JPG]
        assert all(i.mtime == 0 and i.uid == i.gid == 0 and i.uname == i.gname == "" for i in infos)
        assert all(i.mode == 0o644 and i.isfile() for i in infos)


def test_plain_tarfile_read_back_gives_bop_units(shards):
    paths, samples = shards
    with tarfile.open(paths[1]) as tar:
        read = {name: tar.extractfile(name).read() for name in tar.getnames()}
    key = key_of(1, 2)
    sample = samples[key]
    assert json.loads(read[f"{key}.camera.json"]) == {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}
    gt = json.loads(read[f"{key}.gt.json"])
    assert [g["obj_id"] for g in gt] == [1, 9]
    for g, o in zip(gt, sample.objects, strict=True):
        assert set(g) == {"obj_id", "cam_R_m2c", "cam_t_m2c"}
        assert g["cam_R_m2c"] == o.R.ravel().tolist()
        np.testing.assert_allclose(g["cam_t_m2c"], o.t * 1000.0, rtol=0, atol=1e-9)
    gt_info = json.loads(read[f"{key}.gt_info.json"])
    assert gt_info == [json.loads(json.dumps(a.gt_info(), default=lambda x: x.item())) for a in sample.annotations]
    masks = json.loads(read[f"{key}.mask.json"])
    assert isinstance(masks, dict) and list(masks) == ["0", "1"]
    assert [list(m) for m in masks.values()] == [["counts", "size"]] * 2  # pycoco_utils.binary_mask_to_rle's keys
    assert [m["size"] for m in masks.values()] == [[H, W], [H, W]]
    ours = json.loads(read[f"{key}.synthgen.json"])
    assert ours["instance_ids"] == [1, 2] and ours["class_names"] == ["die", "lion_parent"]
    assert ours["in_view_fract"] == [1.0, 1.0] and ours["render"] == {"renderer": "test", "samples": 4}
    assert ours["spec"] == json.loads(json.dumps(sample.spec.to_dict()))
    assert ours["background_skipped"] is False
    depth = np.asarray(Image.open(io.BytesIO(read[f"{key}.depth.png"])))
    assert depth.dtype == np.uint16 and depth.shape == (H, W)


def test_webdataset_reads_the_same_keys_and_fields_as_iter_shard(shards):
    import webdataset as wds

    paths, samples = shards
    ours = [(key, fields) for path in paths for key, fields in iter_shard(path)]
    theirs = list(wds.WebDataset([str(p) for p in paths], shardshuffle=False))
    assert [key for key, _ in ours] == [s["__key__"] for s in theirs] == list(samples)
    for (key, fields), sample in zip(ours, theirs, strict=True):
        assert {k: v for k, v in sample.items() if not k.startswith("__")} == fields
        assert sorted(fields) == sorted(FIELDS_JPG)
        a, b = decode_sample(fields, key=key), decode_sample(sample)
        assert b.key == key and np.array_equal(a.image, b.image)
        assert np.array_equal(a.masks_visib, b.masks_visib)


def test_webdataset_decoders_read_our_image_and_json(shards):
    import webdataset as wds

    paths, _ = shards
    decoded = next(iter(wds.WebDataset([str(paths[0])], shardshuffle=False).decode("rgb8")))
    ours = next(read_shard(paths[0]))
    assert np.array_equal(decoded["rgb.jpg"], ours.image)
    assert decoded["camera.json"]["cam_K"] == K.ravel().tolist()


# ----------------------------------------------------------------------------- round trips


def test_poses_round_trip_through_millimetres_to_a_nanometre(shards):
    paths, samples = shards
    for path in paths:
        for decoded in read_shard(path):
            sample = samples[decoded.key]
            assert decoded.obj_ids == [o.class_id for o in sample.objects]
            for (R, t), o in zip(decoded.poses, sample.objects, strict=True):
                np.testing.assert_allclose(R, o.R, rtol=0, atol=1e-12)
                np.testing.assert_allclose(t, o.t, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(decoded.K, sample.K)


def test_depth_round_trips_to_the_depth_step(shards):
    paths, samples = shards
    for decoded in read_shard(paths[0]):
        depth = samples[decoded.key].depth
        assert decoded.depth.dtype == np.float32
        assert np.abs(decoded.depth - depth).max() <= decoded.depth_scale / 1000.0 / 2 + 1e-6
        assert np.array_equal(decoded.depth == 0, depth == 0)


def test_masks_and_gt_info_round_trip_exactly(shards):
    paths, samples = shards
    for decoded in read_shard(paths[1]):
        sample = samples[decoded.key]
        assert decoded.masks.shape == decoded.masks_visib.shape == (2, H, W)
        for i, a in enumerate(sample.annotations):
            assert np.array_equal(decoded.masks[i], a.mask)
            assert np.array_equal(decoded.masks_visib[i], a.mask_visib)
            assert decoded.gt_info[i]["px_count_visib"] == a.px_count_visib
            assert decoded.gt_info[i]["bbox_obj"] == list(a.bbox_obj)


def test_decoded_sample_is_a_frozen_dataclass_of_typed_fields(shards):
    paths, samples = shards
    decoded = next(read_shard(paths[0]))
    assert isinstance(decoded, DecodedSample) and decoded.key == next(iter(samples))
    assert decoded.image.dtype == np.uint8 and decoded.image.shape == (H, W, 3)
    assert decoded.depth.dtype == np.float32 and decoded.depth.shape == (H, W)
    assert decoded.K.dtype == np.float64 and decoded.K.shape == (3, 3)
    assert decoded.masks.dtype == decoded.masks_visib.dtype == bool
    assert len(decoded.obj_ids) == len(decoded.poses) == len(decoded.gt_info) == len(decoded.masks)
    with pytest.raises(dataclasses.FrozenInstanceError):
        decoded.key = "other"  # type: ignore[misc]
    assert dataclasses.replace(decoded, depth=None).depth is None and decoded.depth is not None


def test_png_images_round_trip_exactly_and_jpeg_closely(tmp_path):
    sample = make_sample(0)
    png = decode_sample({k.split(".", 1)[1]: v for k, v in sample_members("a", sample, "png").items()})
    assert np.array_equal(png.image, sample.image)
    smooth = np.broadcast_to(np.linspace(0, 255, W, dtype=np.uint8)[None, :, None], (H, W, 3)).copy()
    sample.image = smooth
    jpg = decode_sample({k.split(".", 1)[1]: v for k, v in sample_members("a", sample, "jpg", 95).items()})
    assert np.abs(jpg.image.astype(int) - smooth).mean() < 3


def test_depth_member_is_optional(tmp_path):
    members = sample_members("a", make_sample(0), depth=False)
    assert "a.depth.png" not in members
    assert decode_sample({k.split(".", 1)[1]: v for k, v in members.items()}).depth is None


def test_per_instance_lists_follow_the_order_of_the_objects():
    sample = make_sample(0)
    sample.annotations = sample.annotations[::-1]
    members = sample_members("a", sample)
    assert [m["px_count_visib"] for m in json.loads(members["a.gt_info.json"])] == [
        int((sample.instance_ids == i).sum()) for i in (1, 2)
    ]
    assert json.loads(members["a.synthgen.json"])["instance_ids"] == [1, 2]


def test_members_are_returned_in_the_fixed_order():
    members = sample_members("a", make_sample(0))
    assert [name.split(".", 1)[1] for name in members] == [f for f in MEMBER_ORDER if f"a.{f}" in members]


# ----------------------------------------------------------------------------- writer behaviour


def test_identical_samples_give_byte_identical_shards(tmp_path):
    first, _ = write_shards(tmp_path / "a", per_shard=2, shards=1)
    second, _ = write_shards(tmp_path / "b", per_shard=2, shards=1)
    assert first[0].read_bytes() == second[0].read_bytes()
    assert sha256_file(first[0]) == sha256_file(second[0])


def test_close_returns_a_record_of_the_final_file(tmp_path):
    path = tmp_path / "shard-000004.tar"
    writer = ShardWriter(path)
    for j in range(3):
        writer.add(key_of(4, j), sample_members(key_of(4, j), make_sample(j)))
    assert writer.tmp_path.name.startswith(f".shard-000004.tar.tmp-{os.getpid()}-")  # core.files.temp_path
    assert fnmatch(writer.tmp_path.name, TEMP_GLOB)  # removed as stale by a resumed render
    assert writer.tmp_path.exists() and not path.exists()  # nothing under the final name until complete
    record = writer.close()
    assert (record.name, record.samples, record.bytes) == ("shard-000004.tar", 3, path.stat().st_size)
    assert record.sha256 == sha256_file(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard-000004.tar"]
    assert writer.close() is record


def test_writer_aborted_by_an_exception_leaves_no_file(tmp_path):
    path = tmp_path / "shard-000000.tar"
    with pytest.raises(RuntimeError, match="renderer died"), ShardWriter(path) as writer:
        writer.add("000000_000000", sample_members("000000_000000", make_sample(0)))
        raise RuntimeError("renderer died")
    assert list(tmp_path.iterdir()) == []


def test_keys_with_dots_and_repeated_keys_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="no dots"):
        sample_members("scene.3", make_sample(0))
    with ShardWriter(tmp_path / "s.tar") as writer:
        members = sample_members("k1", make_sample(0))
        writer.add("k1", members)
        with pytest.raises(ValueError, match="added twice"):
            writer.add("k1", members)
        with pytest.raises(ValueError, match=r"not named k2\.EXT"):
            writer.add("k2", members)


# ----------------------------------------------------------------------------- corrupt shards


def test_truncated_shard_raises_an_error_naming_the_file(tmp_path):
    (path,), _ = write_shards(tmp_path, per_shard=3, shards=1)
    data = path.read_bytes()
    with tarfile.open(path) as tar:
        boundary = tar.getmembers()[10].offset  # a header boundary inside the second sample
    for cut in (len(data) // 2 + 7, boundary):
        broken = tmp_path / f"cut-{cut}.tar"
        broken.write_bytes(data[:cut])
        with pytest.raises(ShardError, match=rf"{broken.name}: truncated"):
            list(iter_shard(broken))


def test_a_file_that_is_not_a_tar_is_named_in_the_error(tmp_path):
    path = tmp_path / "shard-000000.tar"
    path.write_bytes(b"not a tar at all" * 100)
    with pytest.raises(ShardError, match=r"shard-000000\.tar: not a readable tar"):
        list(iter_shard(path))


def test_missing_or_corrupt_members_are_named_in_the_error(shards):
    paths, _ = shards
    key, fields = next(iter_shard(paths[0]))
    source = f"{paths[0]}:{key}"
    missing = {k: v for k, v in fields.items() if k != "gt.json"}
    with pytest.raises(ShardError, match=rf"{key}: gt.json: missing member"):
        decode_sample(missing, source=source)
    with pytest.raises(ShardError, match=r"mask_visib.json: not valid JSON"):
        decode_sample({**fields, "mask_visib.json": b"[{"}, source=source)
    with pytest.raises(ShardError, match=r"rgb.jpg: not a decodable image"):
        decode_sample({**fields, "rgb.jpg": b"\xff\xd8garbage"}, source=source)
    with pytest.raises(ShardError, match=r"shard-000000.tar:000000_000000: mask.json: has 1 instances"):
        one = json.dumps({"0": json.loads(fields["mask.json"])["0"]}).encode()
        decode_sample({**fields, "mask.json": one}, source=source)
    gap = json.loads(fields["mask.json"])
    gap = json.dumps({"0": gap["0"], "2": gap["1"]}).encode()
    with pytest.raises(ShardError, match=r"000000_000000: mask.json: instance keys must be the indices \"0\" .. \"1\""):
        decode_sample({**fields, "mask.json": gap}, source=source)
    with pytest.raises(ShardError, match=r"mask_visib.json: expected a JSON list or dict, got str"):
        decode_sample({**fields, "mask_visib.json": b'"0"'}, source=source)


def test_dict_masks_in_any_key_order_and_absent_annotations_decode(shards):
    paths, _ = shards
    key, members = next(iter_shard(paths[0]))
    ours = decode_sample(members, key=key)
    # bop_toolkit's inout.save_json sorts keys as strings ("0", "1", "10", "2"): the order on disk is no order
    reordered = dict(reversed(json.loads(members["mask.json"]).items()))
    assert list(reordered) == ["1", "0"]
    theirs = {k: v for k, v in members.items() if k not in ("mask_visib.json", "gt_info.json")}
    theirs["mask.json"] = json.dumps(reordered).encode()
    decoded = decode_sample(theirs, key=key)
    assert np.array_equal(decoded.masks, ours.masks)
    assert not np.array_equal(decoded.masks[0], decoded.masks[1])
    assert decoded.masks_visib is None and decoded.gt_info is None


# ----------------------------------------------------------------------------- bop_toolkit's own reader


def bop_rle_to_binary_mask(rle: dict) -> np.ndarray:
    """bop_toolkit_lib/pycoco_utils.py rle_to_binary_mask, its branch for uncompressed counts, line for line."""
    binary_array = np.zeros(np.prod(rle.get("size")), dtype=bool)
    counts = rle.get("counts")
    start = 0
    for i in range(len(counts) - 1):
        start += counts[i]
        end = start + counts[i + 1]
        binary_array[start:end] = (i + 1) % 2
    return binary_array.reshape(*rle.get("size"), order="F")


def pycocotools_rle_to_binary_mask(rle: dict) -> np.ndarray:
    """The pycocotools decoding (pycoco_utils.rle_to_binary_mask's cocoAPI branch): frPyObjects, then decode."""
    from pycocotools import mask as mask_utils

    height, width = rle["size"]
    return mask_utils.decode(mask_utils.frPyObjects(rle, height, width)).astype(bool)


def bop_io_load_masks(mask_file, rle_to_binary_mask) -> np.ndarray:
    """bop_toolkit_lib/dataset/bop_imagewise.py io_load_masks with instance_ids=None, line for line (what
    bop_webdataset.decode_sample calls on io.BytesIO(sample["mask.json"]) and sample["mask_visib.json"])."""
    masks_rle = json.load(mask_file)
    masks_rle = {int(k): v for k, v in masks_rle.items()}
    instance_ids = sorted(masks_rle.keys())
    return np.stack([rle_to_binary_mask(masks_rle[instance_id]) for instance_id in instance_ids])


def three_instance_sample(seed: int) -> Sample:
    """Three overlapping boxes; instance 3 touches the top-left pixel (an RLE that starts with a 0 count)."""
    rng = np.random.default_rng(seed)
    fulls = [np.zeros((H, W), bool) for _ in range(3)]
    fulls[0][2:14, 3:19] = True
    fulls[1][8:22, 10:30] = True
    fulls[2][0:6, 0:9] = True
    ids = np.zeros((H, W), np.uint16)
    for i, full in enumerate(fulls):
        ids[full] = i + 1  # later instances are in front
    depth = np.where(ids > 0, 0.8, 0.0)
    return sample_from_masks(rng, fulls, [("die", 1), ("lion_parent", 9), ("zebra_child", 12)], ids, depth, K, seed)


@pytest.mark.parametrize("decoder", [bop_rle_to_binary_mask, pycocotools_rle_to_binary_mask])
def test_bop_toolkit_io_load_masks_reads_our_masks(tmp_path, decoder):
    key = "000004_000015"
    sample = three_instance_sample(3)
    path = tmp_path / "shard-000000.tar"
    with ShardWriter(path) as writer:
        writer.add(key, sample_members(key, sample))
    with tarfile.open(path) as tar:  # what webdataset hands bop_webdataset.decode_sample: the raw member bytes
        raw = {name.partition(".")[2]: tar.extractfile(name).read() for name in tar.getnames()}
    gt = json.loads(raw["gt.json"])
    assert [g["obj_id"] for g in gt] == [1, 9, 12]
    for member, field in (("mask.json", "mask"), ("mask_visib.json", "mask_visib")):
        assert list(json.loads(raw[member])) == ["0", "1", "2"]
        theirs = bop_io_load_masks(io.BytesIO(raw[member]), decoder)
        ours = np.stack([getattr(a, field) for a in sample.annotations])
        assert theirs.shape == (len(gt), H, W) and theirs.dtype == bool
        assert np.array_equal(theirs, ours), member
    assert np.any(sample.annotations[0].mask & ~sample.annotations[0].mask_visib)  # the two files differ


def test_a_sample_without_instances_writes_empty_mask_objects(tmp_path):
    sample = sample_from_masks(np.random.default_rng(0), [], [], np.zeros((H, W), np.uint16), np.zeros((H, W)), K, 0)
    members = sample_members("000000_000000", sample)
    assert members["000000_000000.mask.json"] == b"{}" and members["000000_000000.mask_visib.json"] == b"{}"
    assert json.loads(members["000000_000000.gt.json"]) == []
    path = tmp_path / "shard-000000.tar"
    with ShardWriter(path) as writer:
        writer.add("000000_000000", members)
    (decoded,) = read_shard(path)
    assert decoded.masks.shape == decoded.masks_visib.shape == (0, H, W)


def test_a_shard_with_format_version_1_list_masks_still_decodes(tmp_path):
    """Shards written before format_version 2 hold bare lists [RLE, ...]; written here byte by byte."""
    samples = {f"000000_{j:06d}": three_instance_sample(j) if j else make_sample(5) for j in range(2)}
    path = tmp_path / "shard-000000.tar"
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for key, sample in samples.items():
            for name, data in sample_members(key, sample).items():
                field = name.partition(".")[2]
                if field in ("mask.json", "mask_visib.json"):
                    kind = field.removesuffix(".json")
                    rles = [bop_io.mask_to_rle(getattr(a, kind)) for a in sample.annotations]
                    data = json.dumps(rles, separators=(",", ":")).encode()  # as format_version 1 wrote it
                    assert data.startswith(b'[{"counts":[')
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    decoded = list(read_shard(path))
    assert [d.key for d in decoded] == list(samples)
    for d, sample in zip(decoded, samples.values(), strict=True):
        assert d.masks.shape == (len(sample.annotations), H, W)
        assert np.array_equal(d.masks, np.stack([a.mask for a in sample.annotations]))
        assert np.array_equal(d.masks_visib, np.stack([a.mask_visib for a in sample.annotations]))
