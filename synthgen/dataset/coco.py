"""`synthgen export-coco`: a dataset's visible instances as a COCO instances JSON, for 2D detectors.

Reads a synthgen / bop-webdataset dataset (synthgen.dataset.manifest, synthgen.dataset.shards;
docs/architecture.md, "Dataset on disk") and writes

    FILE.json             COCO instances: "info", "images", "annotations", "categories"
    FILE_images/KEY.EXT   each sample's KEY.rgb.jpg / KEY.rgb.png member, byte for byte

- categories: one per class, id = the BOP obj_id, name = the class name (KEY.synthgen.json's
  class_names, else BOP's "obj_000001"); every obj_id of models/models_info.json is listed,
  and every obj_id that occurs, in id order.
- images: one per sample, in shard order; id 1..N, file_name "FILE_images/KEY.EXT", relative
  to the folder of FILE.json (pass that folder as the image root), width, height (pixels).
- annotations: one per instance with a non-empty visible mask (mask_visib); id 1..M,
  image_id, category_id = obj_id, bbox = gt_info's bbox_visib [x, y, w, h] in pixels (the
  pixel (u, v) covers [u, u + 1) x [v, v + 1), so [x, y, w, h] is also COCO's box of the
  mask), area = visible pixel count, iscrowd 0, and segmentation = the visible mask as
  COCO's compressed RLE {"size": [H, W], "counts": str} (pycocotools.mask.encode of the
  column-major uint8 mask, counts decoded to ASCII). Compressed RLE, not the uncompressed
  {"counts": [int, ...]} form, because pycocotools reads it alike in COCO.annToMask,
  loadRes (which calls mask.area on the segmentation) and COCOeval, and detectron2 and
  mmdetection accept it with iscrowd 0.

The JSON is written last and atomically (synthgen.core.files.write_json_atomic), so a
FILE.json that exists has every image it names beside it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.files import write_bytes_atomic, write_json_atomic
from synthgen.core.silhouette import mask_bbox
from synthgen.dataset.manifest import dataset_shards, instance_class_names, load_models_info
from synthgen.dataset.shards import IMAGE_MEMBERS, ShardError, decode_sample, iter_shard

__all__ = ["CocoSummary", "export_coco", "images_dir_for", "mask_to_coco_rle"]

_OBJ_NAME_RE = re.compile(r"^obj_\d+$")


@dataclass(frozen=True)
class CocoSummary:
    """What `export_coco` wrote: the JSON, the image folder and the counts."""

    json_path: Path
    images_dir: Path
    images: int
    annotations: int
    categories: int

    def line(self) -> str:
        """One line for the CLI."""
        return (
            f"wrote {self.json_path} ({self.images} images, {self.annotations} annotations, "
            f"{self.categories} categories; images in {self.images_dir})"
        )


def images_dir_for(json_path: str | Path) -> Path:
    """The image folder beside FILE.json: FILE_images/."""
    json_path = Path(json_path)
    return json_path.with_name(f"{json_path.stem}_images")


def mask_to_coco_rle(mask: np.ndarray) -> dict[str, Any]:
    """COCO's compressed RLE of an (H, W) bool mask, JSON-ready: {"size": [H, W], "counts": str}."""
    from pycocotools import mask as mask_utils

    rle = mask_utils.encode(np.asfortranarray(np.asarray(mask, dtype=np.uint8)))
    return {"size": [int(s) for s in rle["size"]], "counts": rle["counts"].decode("ascii")}


def _bbox(gt_info: list[dict[str, Any]] | None, index: int, mask: np.ndarray, source: str) -> list[int]:
    """bbox_visib of instance `index` from gt_info (or from the mask when there is no gt_info)."""
    if gt_info is None:
        return [int(v) for v in mask_bbox(mask)]
    try:
        box = [int(v) for v in gt_info[index]["bbox_visib"]]
    except (KeyError, TypeError, ValueError) as exc:
        where = f"{source}: gt_info.json: instance {index}: bbox_visib"
        raise ShardError(f"{where}: {exc!r} (expected [x, y, w, h])") from exc
    if len(box) != 4:
        raise ShardError(f"{source}: gt_info.json: instance {index}: bbox_visib {box} (expected [x, y, w, h])")
    return box


def export_coco(dataset_dir: str | Path, out: str | Path, split: str | None = None) -> CocoSummary:
    """Write a dataset (or one split) as COCO instances: OUT (JSON) plus OUT_images/ (see the module docstring).

    Args:
        dataset_dir: the dataset folder (dataset.json, or shard-*.tar files).
        out: the JSON file to write, e.g. "coco/train.json"; its folder is created.
        split: export this split only (default: every shard).

    Returns:
        A CocoSummary (paths and counts).

    Raises:
        FileNotFoundError: the folder has no manifest and no shards.
        ValueError: an unknown split, an OUT that does not end in .json, a key in two
            shards, one obj_id named two ways, or a sample without visible masks
            (ShardError names the shard, key and member).
    """
    dataset_dir, out = Path(dataset_dir), Path(out)
    if out.suffix.lower() != ".json":
        raise ValueError(f"--out {out}: expected a .json file, e.g. {out.with_suffix('.json')}")
    shards = dataset_shards(dataset_dir, split)
    if not shards:
        raise FileNotFoundError(f"{dataset_dir}: no shards to export (split {split!r}); render some first")
    try:
        models_info = load_models_info(dataset_dir)
    except FileNotFoundError:
        models_info = {}  # a bop-webdataset without models: categories from the samples alone
    images_dir = images_dir_for(out)
    images_dir.mkdir(parents=True, exist_ok=True)

    names: dict[int, tuple[str, str]] = {}  # obj_id -> (name, where it was first seen)
    seen: dict[str, str] = {}  # key -> source
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    for entry in shards:
        for key, fields in iter_shard(entry.path):
            source = f"{entry.path}:{key}"
            if key in seen:
                raise ValueError(f"{source}: sample key {key!r} also in {seen[key]}; keys must be unique to export")
            seen[key] = source
            sample = decode_sample(fields, source=source, key=key)
            if sample.masks_visib is None:
                raise ShardError(
                    f"{source}: mask_visib.json: missing; COCO segmentations need the visible masks "
                    "(re-render, or import the BOP split with its mask_visib folder)"
                )
            rgb = next(m for m in IMAGE_MEMBERS if m in fields)  # decode_sample found one
            image_path = images_dir / f"{key}.{rgb.rpartition('.')[2]}"
            write_bytes_atomic(image_path, bytes(fields[rgb]), fsync=False)
            height, width = sample.image.shape[:2]
            image_id = len(images) + 1
            images.append(
                {
                    "id": image_id,
                    "file_name": f"{images_dir.name}/{image_path.name}",
                    "width": int(width),
                    "height": int(height),
                }
            )
            obj_ids = sample.obj_ids
            for obj_id, name in zip(obj_ids, instance_class_names(obj_ids, sample.synthgen), strict=True):
                known = names.get(obj_id)
                if known is None or (_OBJ_NAME_RE.match(known[0]) and not _OBJ_NAME_RE.match(name)):
                    names[obj_id] = (name, source)
                elif known[0] != name and not _OBJ_NAME_RE.match(name):
                    raise ValueError(
                        f"{source}: synthgen.json: class_names: obj_id {obj_id} is {name!r} here but "
                        f"{known[0]!r} in {known[1]}; one obj_id must have one class name"
                    )
            for index, (obj_id, mask) in enumerate(zip(obj_ids, sample.masks_visib, strict=True)):
                area = int(mask.sum())
                if area == 0:
                    continue  # fully occluded or out of view: nothing for a 2D detector to see
                annotations.append(
                    {
                        "id": len(annotations) + 1,
                        "image_id": image_id,
                        "category_id": int(obj_id),
                        "bbox": _bbox(sample.gt_info, index, mask, source),
                        "area": area,
                        "iscrowd": 0,
                        "segmentation": mask_to_coco_rle(mask),
                    }
                )

    for obj_id in models_info:
        names.setdefault(obj_id, (f"obj_{obj_id:06d}", str(dataset_dir)))
    categories = [{"id": int(obj_id), "name": names[obj_id][0], "supercategory": "object"} for obj_id in sorted(names)]
    coco = {
        "info": {
            "description": f"synthgen export-coco of {dataset_dir}" + (f" (split {split})" if split else ""),
            "version": "1.0",
        },
        "licenses": [],
        "images": images,
        "annotations": annotations,
        "categories": categories,
    }
    write_json_atomic(out, coco)
    return CocoSummary(out, images_dir, len(images), len(annotations), len(categories))
