"""Convert between the BOP benchmark's scenewise folders and synthgen's shards.

bop-scenewise (bop_toolkit docs/bop_datasets_format.md; bop_toolkit_lib/dataset/
bop_scenewise.py) is how BOP datasets are downloaded:

    SPLIT/NNNNNN/scene_gt.json        {"im_id": [{"obj_id", "cam_R_m2c", "cam_t_m2c"}, ...]}
    SPLIT/NNNNNN/scene_camera.json    {"im_id": {"cam_K", "depth_scale", ["cam_R_w2c", "cam_t_w2c"], ...}}
    SPLIT/NNNNNN/scene_gt_info.json   {"im_id": [{"bbox_obj", "bbox_visib", ...}, ...]} (optional)
    SPLIT/NNNNNN/rgb/IIIIII.png|jpg   (gray cameras, ITODD: gray/IIIIII.tif, 8-bit)
    SPLIT/NNNNNN/depth/IIIIII.png     uint16, mm / depth_scale (optional; ITODD: .tif)
    SPLIT/NNNNNN/mask/IIIIII_GGGGGG.png, mask_visib/IIIIII_GGGGGG.png
                                      0/255 per instance GGGGGG of scene_gt (optional)
    MODELS/models_info.json, obj_XXXXXX.ply   (and often MODELS/../models_eval/, the same
                                      objects resampled for BOP's pose errors)

synthgen's layout is docs/architecture.md, "Dataset on disk" (members KEY.rgb.png,
KEY.gt.json, ...; the manifest dataset.json; key_to_shard.json; models/; names and
files through synthgen.dataset.manifest). Both sides are in BOP units, so translations,
cameras, gt_info and depth PNGs are copied value for value and image bytes are never
re-encoded; masks change form (PNG <-> COCO RLE via synthgen.dataset.bop_io; an import
writes the mask files as {"0": RLE, ...}, an export also reads the bare lists of
format_version 1). What an import changes, and why:

- rotations (cam_R_m2c, and cam_R_w2c where scene_camera has it): BOP publishes them to
  6 decimals, from sources that were sometimes less precise (LM-O's are orthonormal only
  to ~3e-4), so each is stored as its nearest proper rotation (SVD); one that is clearly no
  rotation (shards.ROTATION_ATOL) is refused. The count and the largest change max |R* - R|
  (with the file, image and instance) go to dataset.json "import_bop" and to stderr.
- a gray image (gray/IIIIII.tif) becomes member KEY.gray.tiff, BOP webdataset's name, bytes
  unchanged; a depth TIFF becomes KEY.depth.png with the same uint16 values (listed in
  KEY.synthgen.json "converted"). Export writes gray.tiff back to gray/IIIIII.tif.
- a models_eval/ folder beside the given models/ is copied to OUT/models_eval/ (recorded
  as dataset.json "models_eval"; `python -m train eval --models DIR/models_eval` scores on it).

`import_bop` keys sample (scene, image) as f"{scene_id:06d}_{im_id:06d}" (the BOP
toolkit's webdataset key) and records both ids in KEY.synthgen.json as
{"source": "bop", "scene_id", "im_id", "omitted": [members the split could not supply]}.

`export_bop` scene-id rule: a sample imported from BOP goes back to its own scene_id
and im_id (so import then export restores the original folders); any other sample
(rendered by synthgen) goes to scene = the global index of its shard (the manifest's
shard_index, which is also the first number of a rendered key) and im_id = its position
in the shard: one scene folder per shard. Each split of the dataset becomes a folder
of scenes: OUT/<split>/NNNNNN/ (an unsplit dataset: OUT/NNNNNN/), models in OUT/models/.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.files import TEMP_GLOB, temp_path, write_bytes_atomic
from synthgen.core.geometry import nearest_rotation
from synthgen.dataset import bop_io
from synthgen.dataset.manifest import (
    manifest_path,
    new_manifest,
    read_manifest,
    shard_name,
    shard_record,
    shard_relpath,
    write_key_to_shard,
    write_manifest,
)
from synthgen.dataset.shards import (
    IMAGE_MEMBERS,
    SampleError,
    ShardWriter,
    SkippedSamples,
    _json_bytes,
    decode_sample,
    iter_shard,
    pose_problem,
    sha256_file,
)

__all__ = ["BopFormatError", "export_bop", "import_bop"]

_SCENE_RE = re.compile(r"^\d+$")
_MASK_RE = re.compile(r"^(\d+)_(\d+)\.png$")
_RGB_EXTS = (".png", ".jpg", ".jpeg")
_GRAY_EXTS = (".tif", ".tiff", ".png")  # ITODD: gray/IIIIII.tif (8-bit)
_DEPTH_EXTS = (".png", ".tif", ".tiff")  # ITODD: depth/IIIIII.tif (16-bit)
_IMAGE_MODES = ("L", "LA", "P", "RGB", "RGBA")  # 8-bit images, which decode_sample turns into (H, W, 3) uint8
_FLOAT_NOISE = 1e-12  # max |R R^T - I| of a rotation stored at float64 precision: kept as it is


class BopFormatError(ValueError):
    """A BOP folder or a synthgen dataset cannot be converted (the message names the file and why)."""


# ----------------------------------------------------------------------------- small helpers


def _load_json(path: Path, expected: type) -> Any:
    if not path.is_file():
        raise BopFormatError(f"{path}: missing")
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise BopFormatError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(value, expected):
        raise BopFormatError(f"{path}: expected a JSON {expected.__name__}, got {type(value).__name__}")
    return value


def _by_image_id(path: Path, table: dict[str, Any]) -> dict[int, Any]:
    """{"3": v} -> {3: v}, refusing keys that are not non-negative integers."""
    out: dict[int, Any] = {}
    for key, value in table.items():
        if not (isinstance(key, str) and key.isdigit()):
            raise BopFormatError(f"{path}: key {key!r} is not an image id (expected a non-negative integer)")
        out[int(key)] = value
    return out


def _write_export_file(path: Path, data: bytes) -> None:
    """A file inside export's temporary folder, which is renamed into place whole at the end
    (so no fsync per file: a crash loses only the unfinished export)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, data, fsync=False)


def _bop_scene_json(table: dict[int, Any]) -> bytes:
    """BOP's own layout (inout.save_json): one image per line, ids in numeric order."""
    lines = [f'  "{im_id}": {json.dumps(table[im_id], sort_keys=True)}' for im_id in sorted(table)]
    return ("{\n" + ",\n".join(lines) + "\n}").encode("utf-8")


def _image_size(path: Path, what: str) -> tuple[tuple[int, int], str]:
    """((H, W), PIL mode) of an image file, reading only its header."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return (im.height, im.width), im.mode
    except (OSError, UnidentifiedImageError) as exc:
        raise BopFormatError(f"{path}: not a readable {what} ({exc})") from exc


def _read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            mask = np.asarray(im.convert("L")) > 0
    except (OSError, UnidentifiedImageError) as exc:
        raise BopFormatError(f"{path}: not a readable mask PNG ({exc})") from exc
    if mask.shape != shape:
        raise BopFormatError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, the image is {shape[1]}x{shape[0]}")
    return mask


def _mask_png(mask: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.where(mask, 255, 0).astype(np.uint8), mode="L").save(buf, format="PNG")
    return buf.getvalue()


# ----------------------------------------------------------------------------- import


class _Corrections:
    """The rotations an import re-orthonormalised: how many, and the largest change (max |R* - R|)."""

    def __init__(self) -> None:
        self.count = 0
        self.largest = 0.0
        self.where = ""

    def add(self, change: float, where: str) -> None:
        self.count += 1
        if change > self.largest:
            self.largest, self.where = change, where

    def record(self) -> dict[str, Any]:
        return {"rotations_corrected": self.count, "max_rotation_correction": self.largest,
                "max_rotation_correction_at": self.where}  # fmt: skip


def _proper_rotation(
    values: Any, names: tuple[str, str], t_values: Any, where: str, fixes: _Corrections
) -> list[float]:
    """A stored 3x3 rotation (9 numbers, row-major) as the nearest proper rotation (SVD).

    BOP writes rotations to 6 decimals, so they are orthonormal only to about 1e-6 (and some
    splits, e.g. LM-O, to 3e-4 from their sources); the nearest rotation is stored instead and
    the change (max |R* - R|) counted in `fixes`. A matrix already orthonormal to float64
    precision is kept as it is, so an import then export gives back the same numbers.

    Raises:
        BopFormatError: not 9 / 3 finite numbers, or clearly not a rotation (shards.ROTATION_ATOL).
    """
    try:
        R = np.asarray(values, dtype=np.float64)
        t = np.asarray(t_values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BopFormatError(f"{where}: {names[0]} / {names[1]}: not numbers ({exc})") from exc
    if R.size != 9 or t.size != 3:
        raise BopFormatError(
            f"{where}: {names[0]} has {R.size} numbers, {names[1]} {t.size} (expected 9: 3x3 row-major, and 3: mm)"
        )
    R = R.reshape(3, 3)
    problem = pose_problem(R, t.reshape(3), names=names)
    if problem:
        raise BopFormatError(f"{where}: {problem}")
    if float(np.abs(R @ R.T - np.eye(3)).max()) <= _FLOAT_NOISE:
        return [float(v) for v in R.reshape(-1)]
    fixed = nearest_rotation(R)
    fixes.add(float(np.abs(fixed - R).max()), where)
    return [float(v) for v in fixed.reshape(-1)]


def _models_classes(models_dir: Path) -> list[int]:
    """Object ids of a BOP models folder, checked against its PLY files."""
    info_path = models_dir / "models_info.json"
    info = _by_image_id(info_path, _load_json(info_path, dict))
    for obj_id in sorted(info):
        if not (models_dir / f"obj_{obj_id:06d}.ply").is_file():
            raise BopFormatError(
                f"{models_dir / f'obj_{obj_id:06d}.ply'}: missing (models_info.json lists object {obj_id})"
            )
    if not info:
        raise BopFormatError(f"{info_path}: lists no objects")
    return sorted(info)


def _scene_images(scene_dir: Path, obj_ids: set[int], fixes: _Corrections) -> list[tuple[int, dict[str, Any]]]:
    """Check one scene folder; return [(im_id, {"gt", "camera", "gt_info", "rgb", ...}), ...]."""
    gt_path, cam_path, info_path = (scene_dir / n for n in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"))
    scene_gt = _by_image_id(gt_path, _load_json(gt_path, dict))
    scene_camera = _by_image_id(cam_path, _load_json(cam_path, dict))
    scene_gt_info = _by_image_id(info_path, _load_json(info_path, dict)) if info_path.exists() else None
    extra = sorted(set(scene_camera) - set(scene_gt))
    if extra:
        raise BopFormatError(f"{cam_path}: images {extra[:5]} have no entry in {gt_path.name} (expected the same ids)")
    image_dir = scene_dir / "rgb"
    exts = _RGB_EXTS
    if not image_dir.is_dir() and (scene_dir / "gray").is_dir():  # ITODD: gray images only
        image_dir, exts = scene_dir / "gray", _GRAY_EXTS
    if not image_dir.is_dir():
        raise BopFormatError(f"{image_dir}: missing (expected rgb/ or, for gray cameras such as ITODD's, gray/)")
    has_depth = (scene_dir / "depth").is_dir()
    mask_files: dict[str, dict[int, list[int]]] = {}
    for kind in ("mask", "mask_visib"):
        if (scene_dir / kind).is_dir():
            found: dict[int, list[int]] = {}
            for p in (scene_dir / kind).iterdir():
                m = _MASK_RE.match(p.name)
                if m:
                    found.setdefault(int(m.group(1)), []).append(int(m.group(2)))
            mask_files[kind] = found

    images = []
    for im_id in sorted(scene_gt):
        gt = scene_gt[im_id]
        where = f"{gt_path}: image {im_id}"
        if not isinstance(gt, list):
            raise BopFormatError(f"{where}: expected a list of instances, got {type(gt).__name__}")
        records = []
        for i, rec in enumerate(gt):
            if not isinstance(rec, dict) or not {"obj_id", "cam_R_m2c", "cam_t_m2c"} <= set(rec):
                got = sorted(rec) if isinstance(rec, dict) else type(rec).__name__
                raise BopFormatError(f"{where}: instance {i}: got {got} (expected obj_id, cam_R_m2c, cam_t_m2c)")
            R = _proper_rotation(
                rec["cam_R_m2c"], ("cam_R_m2c", "cam_t_m2c"), rec["cam_t_m2c"], f"{where}: instance {i}", fixes
            )
            try:
                obj_id = int(rec["obj_id"])
            except (TypeError, ValueError) as exc:
                raise BopFormatError(f"{where}: instance {i}: obj_id {rec['obj_id']!r} is not an integer") from exc
            if obj_id not in obj_ids:
                raise BopFormatError(f"{where}: instance {i}: obj_id {obj_id} is not in models_info.json")
            records.append({"obj_id": obj_id, "cam_R_m2c": R, "cam_t_m2c": rec["cam_t_m2c"]})
            records[-1].update({k: v for k, v in rec.items() if k not in records[-1]})
        if im_id not in scene_camera:
            raise BopFormatError(f"{cam_path}: no camera for image {im_id} (listed in {gt_path.name})")
        camera = scene_camera[im_id]
        try:
            bop_io.camera_from_bop(camera)
        except (TypeError, ValueError, AttributeError) as exc:
            raise BopFormatError(f"{cam_path}: image {im_id}: {exc}") from exc
        if "cam_R_w2c" in camera or "cam_t_w2c" in camera:  # real scenes carry the camera pose in the world
            names = ("cam_R_w2c", "cam_t_w2c")
            if not all(n in camera for n in names):
                raise BopFormatError(
                    f"{cam_path}: image {im_id}: has one of cam_R_w2c / cam_t_w2c (expected both or neither)"
                )
            camera = {
                **camera,
                "cam_R_w2c": _proper_rotation(
                    camera["cam_R_w2c"], names, camera["cam_t_w2c"], f"{cam_path}: image {im_id}", fixes
                ),
            }
        item: dict[str, Any] = {"gt": records, "camera": camera, "omitted": []}
        if scene_gt_info is not None:
            if im_id not in scene_gt_info:
                raise BopFormatError(f"{info_path}: no entry for image {im_id} (listed in {gt_path.name})")
            gt_info = scene_gt_info[im_id]
            if not isinstance(gt_info, list) or len(gt_info) != len(gt):
                n = len(gt_info) if isinstance(gt_info, list) else type(gt_info).__name__
                raise BopFormatError(f"{info_path}: image {im_id} has {n} instances, {gt_path.name} has {len(gt)}")
            item["gt_info"] = gt_info
        else:
            item["omitted"].append("gt_info.json")
        found_images = [image_dir / f"{im_id:06d}{ext}" for ext in exts if (image_dir / f"{im_id:06d}{ext}").is_file()]
        if not found_images:
            raise BopFormatError(f"{image_dir / f'{im_id:06d}{exts[0]}'}: missing (image {im_id} is in {gt_path.name})")
        if len(found_images) > 1:
            names = ", ".join(p.name for p in found_images)
            raise BopFormatError(f"{image_dir}: image {im_id} is there twice ({names})")
        item["rgb"] = found_images[0]
        item["shape"], mode = _image_size(found_images[0], f"{image_dir.name} image")
        if mode not in _IMAGE_MODES:
            raise BopFormatError(
                f"{found_images[0]}: PIL mode {mode} (expected 8-bit gray or RGB, modes {', '.join(_IMAGE_MODES)})"
            )
        if has_depth:
            depths = [scene_dir / "depth" / f"{im_id:06d}{ext}" for ext in _DEPTH_EXTS]
            depths = [d for d in depths if d.is_file()]
            if not depths:
                raise BopFormatError(
                    f"{scene_dir / 'depth' / f'{im_id:06d}.png'}: missing (depth/ exists and image {im_id} is in "
                    f"{gt_path.name})"
                )
            depth = depths[0]
            shape, mode = _image_size(depth, "depth image")
            if mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise BopFormatError(f"{depth}: expected a single-channel 16-bit PNG, got PIL mode {mode}")
            if shape != item["shape"]:
                height, width = item["shape"]
                raise BopFormatError(f"{depth}: depth is {shape[1]}x{shape[0]}, the image is {width}x{height}")
            if "depth_scale" not in camera:
                raise BopFormatError(f"{cam_path}: image {im_id} has a depth image but no depth_scale (mm per unit)")
            item["depth"] = depth
        for kind in ("mask", "mask_visib"):
            if kind not in mask_files:
                item["omitted"].append(f"{kind}.json")
                continue
            found = sorted(mask_files[kind].get(im_id, []))
            if found != list(range(len(gt))):
                raise BopFormatError(
                    f"{scene_dir / kind}: image {im_id} has masks for instances {found}, {gt_path.name} has "
                    f"{len(gt)} instances (expected {im_id:06d}_000000.png .. {im_id:06d}_{len(gt) - 1:06d}.png)"
                )
            item[kind] = [scene_dir / kind / f"{im_id:06d}_{i:06d}.png" for i in range(len(gt))]
        images.append((im_id, item))
    return images


def _depth_png_from_tiff(path: Path) -> bytes:
    import cv2

    values = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if values is None or values.dtype != np.uint16 or values.ndim != 2:
        got = "unreadable" if values is None else f"{values.dtype} {values.shape}"
        raise BopFormatError(f"{path}: expected a single-channel 16-bit depth TIFF, got {got}")
    ok, buf = cv2.imencode(".png", values)
    if not ok:
        raise BopFormatError(f"{path}: OpenCV could not write its values as a 16-bit PNG")
    return buf.tobytes()


def _import_members(key: str, scene_id: int, im_id: int, item: dict[str, Any]) -> dict[str, bytes]:
    """The tar members of one BOP image, in synthgen's member names and JSON layout."""
    image: Path = item["rgb"]
    if image.parent.name == "gray" and image.suffix in (".tif", ".tiff"):
        member = "gray.tiff"  # BOP's webdataset member of gray images (bop_webdataset.decode_sample)
    else:
        member = "rgb.png" if image.suffix == ".png" else "rgb.jpg"
    members = {f"{key}.{member}": image.read_bytes()}
    converted: list[str] = []
    if "depth" in item:
        depth: Path = item["depth"]
        if depth.suffix == ".png":
            members[f"{key}.depth.png"] = depth.read_bytes()
        else:  # a 16-bit TIFF (ITODD): the same uint16 values as the PNG BOP's webdataset expects
            members[f"{key}.depth.png"] = _depth_png_from_tiff(depth)
            converted.append(f"{depth.parent.name}/{depth.name} -> depth.png (the same uint16 values)")
    members[f"{key}.camera.json"] = _json_bytes(item["camera"], f"{key}.camera.json")
    members[f"{key}.gt.json"] = _json_bytes(item["gt"], f"{key}.gt.json")
    if "gt_info" in item:
        members[f"{key}.gt_info.json"] = _json_bytes(item["gt_info"], f"{key}.gt_info.json")
    for kind in ("mask", "mask_visib"):
        if kind in item:
            rles = [bop_io.mask_to_rle(_read_mask(p, item["shape"])) for p in item[kind]]
            members[f"{key}.{kind}.json"] = _json_bytes(bop_io.rles_to_bop(rles), f"{key}.{kind}.json")
    ours: dict[str, Any] = {"source": "bop", "scene_id": scene_id, "im_id": im_id, "omitted": item["omitted"]}
    if converted:
        ours["converted"] = converted
    members[f"{key}.synthgen.json"] = _json_bytes(ours, f"{key}.synthgen.json")
    return members


def import_bop(
    split_dir: str | Path,
    models_dir: str | Path,
    out_dir: str | Path,
    shard_size: int = 100,
    split: str = "",
) -> Path:
    """Import a BOP scenewise split (e.g. ycbv/train_pbr) as a synthgen dataset.

    Every scene folder (a name of digits) and every image of its scene_gt.json becomes
    one sample keyed f"{scene_id:06d}_{im_id:06d}", in (scene, image) order, cut into
    shards of `shard_size` (OUT[/split]/shard-NNNNNN.tar, each written atomically).
    Values stay in BOP units and image / depth bytes are copied unchanged, except the
    rotations, each stored as its nearest proper rotation (module docstring), and a depth
    TIFF, stored as a PNG of the same values; mask PNGs become COCO RLE. Members the split
    lacks (scene_gt_info.json, mask/, mask_visib/) are left out and listed in
    KEY.synthgen.json "omitted". Each image keeps its own size. dataset.json is written
    last (source "import-bop", config null, classes "obj_XXXXXX", state "complete",
    "import_bop": {rotations_corrected, max_rotation_correction, max_rotation_correction_at},
    "models_eval"), so a folder without it is not a dataset; models_dir is copied to
    OUT/models/, a models_eval/ beside it to OUT/models_eval/.

    Args:
        split_dir: the BOP split folder holding scene folders NNNNNN/.
        models_dir: the BOP models folder (models_info.json, obj_XXXXXX.ply, textures).
        out_dir: the dataset folder to create (must not hold a dataset.json yet).
        shard_size: samples per shard (>= 1).
        split: put the shards in OUT/<split>/ (a split of the dataset) instead of OUT/.

    Returns:
        out_dir as a Path.

    Raises:
        BopFormatError: naming the file and the problem: a missing scene_gt.json /
            scene_camera.json / models_info.json, an image referenced but missing, an
            obj_id without a model, a cam_R_m2c / cam_R_w2c that is clearly no rotation,
            instance counts of scene_gt, scene_gt_info and the masks that disagree, sizes
            that disagree, an image that is not 8-bit gray or RGB, a depth image that is not
            16-bit, a models_eval/ with other objects, an out_dir that holds a dataset.
    """
    from synthgen import __version__

    split_dir, models_dir, out = Path(split_dir), Path(models_dir), Path(out_dir)
    if not isinstance(shard_size, int) or shard_size < 1:
        raise BopFormatError(f"shard_size: {shard_size!r} (expected an integer >= 1)")
    if split and not re.match(r"^[A-Za-z0-9_\-]+$", split):
        raise BopFormatError(f"split: {split!r} (expected letters, digits, '_' or '-')")
    if not split_dir.is_dir():
        raise BopFormatError(f"{split_dir}: not a folder (expected a BOP split with scene folders NNNNNN/)")
    if manifest_path(out).exists():
        raise BopFormatError(f"{manifest_path(out)}: {out} already holds a dataset; import into a new folder")
    obj_ids = _models_classes(models_dir)
    scene_dirs = [p for p in split_dir.iterdir() if p.is_dir() and _SCENE_RE.match(p.name)]
    scene_dirs.sort(key=lambda p: int(p.name))
    if not scene_dirs:
        raise BopFormatError(f"{split_dir}: no scene folders (expected NNNNNN/ with scene_gt.json, ...)")
    # check every scene before writing anything, so a bad split leaves no shards behind
    fixes = _Corrections()
    samples = [(int(d.name), im_id, item) for d in scene_dirs for im_id, item in _scene_images(d, set(obj_ids), fixes)]
    models_eval = _models_eval_folder(models_dir, obj_ids)
    keys = [f"{scene_id:06d}_{im_id:06d}" for scene_id, im_id, _ in samples]
    if len(set(keys)) != len(keys):
        raise BopFormatError(f"{split_dir}: two scene folders have the same scene id (e.g. 1/ and 000001/)")

    folder = out / split if split else out
    folder.mkdir(parents=True, exist_ok=True)
    for stale in {*folder.glob(TEMP_GLOB), *out.glob(TEMP_GLOB)}:  # a killed import's shards, models folder
        if stale.is_dir():
            shutil.rmtree(stale)
        else:
            stale.unlink()
    shards: dict[str, dict[str, Any]] = {}
    for index, start in enumerate(range(0, len(samples), shard_size)):
        name = shard_name(index)
        chunk, chunk_keys = samples[start : start + shard_size], keys[start : start + shard_size]
        with ShardWriter(folder / name) as writer:
            for (scene_id, im_id, item), key in zip(chunk, chunk_keys, strict=True):
                writer.add(key, _import_members(key, scene_id, im_id, item))
            record = writer.close()
        shards[shard_relpath(split, name)] = shard_record(record, index, split, chunk_keys)
    write_key_to_shard(out, split, shards)

    _copy_folder(models_dir, out / "models")
    if models_eval is not None:
        _copy_folder(models_eval, out / "models_eval")

    manifest = new_manifest(
        {
            "config": None,
            "config_hash": None,
            "source": "import-bop",
            "source_dir": str(split_dir.resolve()),
            "models_dir": str(models_dir.resolve()),
            "models_eval": "models_eval" if models_eval is not None else None,
            "import_bop": fixes.record(),
            "seed": None,
            "versions": {"synthgen": __version__},
            "classes": [f"obj_{obj_id:06d}" for obj_id in obj_ids],
            "images": len(samples),
            "shards": shards,
            "state": "complete",
        }
    )
    write_manifest(out, manifest)
    if fixes.count:
        print(
            f"synthgen import-bop: {fixes.count} rotations re-orthonormalised (nearest proper rotation, SVD); "
            f"largest change max |R* - R| = {fixes.largest:.2g} at {fixes.where}",
            file=sys.stderr,
        )
    return out


def _copy_folder(src: Path, dst: Path) -> None:
    """Copy a folder into place whole (a temporary sibling renamed), replacing what was there."""
    tmp = temp_path(dst)
    try:
        shutil.copytree(src, tmp)
        if dst.exists():
            shutil.rmtree(dst)
        tmp.replace(dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _models_eval_folder(models_dir: Path, obj_ids: list[int]) -> Path | None:
    """BOP's evaluation models (a `models_eval/` beside `models/`: the same objects, resampled
    uniformly for pose_error), checked to hold every object; None when there is none."""
    folder = models_dir.parent / "models_eval"
    if models_dir.name != "models" or not folder.is_dir():
        return None
    eval_ids = _models_classes(folder)
    if eval_ids != obj_ids:
        raise BopFormatError(
            f"{folder / 'models_info.json'}: lists objects {eval_ids}, {models_dir / 'models_info.json'} {obj_ids} "
            "(expected the same objects; remove the stale models_eval/ or pass --models to the folder to use)"
        )
    return folder


# ----------------------------------------------------------------------------- export


class _BadSample(BopFormatError, SampleError):
    """A sample export cannot write: a BopFormatError, and a SampleError that on_error "skip" skips."""


class _Scene:
    """What export collects for one output scene folder."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.gt: dict[int, Any] = {}
        self.camera: dict[int, Any] = {}
        self.gt_info: dict[int, Any] = {}
        self.keys: dict[int, str] = {}


def _sample_json(fields: dict[str, bytes], member: str, source: str, expected: type | tuple[type, ...]) -> Any:
    try:
        value = json.loads(fields[member])
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise BopFormatError(f"{source}: {member}: not valid JSON ({exc})") from exc
    if not isinstance(value, expected):
        names = " or ".join(t.__name__ for t in (expected if isinstance(expected, tuple) else (expected,)))
        raise BopFormatError(f"{source}: {member}: expected a JSON {names}, got {type(value).__name__}")
    return value


def _export_sample(
    scenes: dict[tuple[str, int], _Scene],
    split_out: Path,
    split: str,
    key: str,
    fields: dict[str, bytes],
    source: str,
    default_ids: tuple[int, int],
) -> None:
    for member in ("camera.json", "gt.json"):
        if member not in fields:
            raise BopFormatError(f"{source}: {member}: missing member")
    # what BOP would read must be sound: JSON, finite rotations, depth_scale > 0, RLEs of the image's
    # size whose counts sum to H * W (raises SampleError naming the member); the bytes are copied as stored
    try:
        decode_sample(fields, source=source, key=key)
    except SampleError as exc:
        raise _BadSample(str(exc), exc.shard, exc.key, exc.member, exc.instance) from exc
    rgb = next(m for m in IMAGE_MEMBERS if m in fields)  # decode_sample found one
    ours = _sample_json(fields, "synthgen.json", source, dict) if "synthgen.json" in fields else {}
    if ours.get("source") == "bop":
        try:
            scene_id, im_id = int(ours["scene_id"]), int(ours["im_id"])
        except (KeyError, TypeError, ValueError) as exc:
            raise BopFormatError(f"{source}: synthgen.json: source 'bop' without integer scene_id / im_id") from exc
    else:
        scene_id, im_id = default_ids
    scene = scenes.get((split, scene_id))
    if scene is None:
        scene = scenes[(split, scene_id)] = _Scene(split_out / f"{scene_id:06d}")
    if im_id in scene.keys:
        raise BopFormatError(
            f"{source}: goes to scene {scene_id} image {im_id}, which sample {scene.keys[im_id]} already took"
        )
    scene.keys[im_id] = key
    camera = _sample_json(fields, "camera.json", source, dict)
    gt = _sample_json(fields, "gt.json", source, list)
    scene.camera[im_id], scene.gt[im_id] = camera, gt
    if "gt_info.json" in fields:
        gt_info = _sample_json(fields, "gt_info.json", source, list)
        if len(gt_info) != len(gt):
            raise BopFormatError(f"{source}: gt_info.json has {len(gt_info)} instances, gt.json has {len(gt)}")
        scene.gt_info[im_id] = gt_info
    if rgb == "gray.tiff":  # an imported gray camera's image goes back to gray/, as BOP names it
        _write_export_file(scene.folder / "gray" / f"{im_id:06d}.tif", fields[rgb])
    else:
        _write_export_file(scene.folder / "rgb" / f"{im_id:06d}.{rgb.split('.')[1]}", fields[rgb])
    if "depth.png" in fields:
        _write_export_file(scene.folder / "depth" / f"{im_id:06d}.png", fields["depth.png"])
    for kind in ("mask", "mask_visib"):
        member = f"{kind}.json"
        if member not in fields:
            continue
        parsed = _sample_json(fields, member, source, (dict, list))
        try:  # {"0": RLE, ...} (BOP, ours since format_version 2) or [RLE, ...] (format_version 1)
            rles = bop_io.rles_from_bop(parsed)
        except ValueError as exc:
            raise BopFormatError(f"{source}: {member}: {exc}") from exc
        if len(rles) != len(gt):
            raise BopFormatError(f"{source}: {member} has {len(rles)} instances, gt.json has {len(gt)}")
        for i, rle in enumerate(rles):
            try:
                mask = bop_io.rle_to_mask(rle)
            except (TypeError, ValueError) as exc:
                raise BopFormatError(f"{source}: {member}: instance {i}: {exc}") from exc
            _write_export_file(scene.folder / kind / f"{im_id:06d}_{i:06d}.png", _mask_png(mask))


def export_bop(dataset_dir: str | Path, out_dir: str | Path, on_error: str = "raise") -> Path:
    """Write a synthgen dataset as BOP scenewise folders.

    Layout: OUT/models/ (a copy of DIR/models/), and per split of the dataset a folder
    of scenes OUT/<split>/NNNNNN/ (an unsplit dataset: OUT/NNNNNN/) with rgb/ (the
    stored bytes, never re-encoded), depth/ (the stored PNGs), mask/ and mask_visib/
    (0/255 uint8 PNGs IIIIII_GGGGGG.png from the RLEs), scene_gt.json,
    scene_camera.json (the stored camera.json: cam_K, depth_scale and whatever else
    an import brought) and scene_gt_info.json, in BOP's JSON layout. Scene ids: a
    sample imported from BOP goes back to its own scene_id / im_id; any other sample
    goes to scene = its shard's global shard_index, im_id = its position in the shard.
    Everything is written in a temporary sibling folder renamed to out_dir at the end.

    Args:
        dataset_dir: a complete synthgen dataset (dataset.json state "complete").
        out_dir: where to write; must not exist or be empty.
        on_error: a bad sample or corrupt shard: "raise" (nothing is written), or "skip"
            (the sample, or the rest of the shard, is left out of the export and counted
            on stderr; the other samples keep their scene and image ids).

    Returns:
        out_dir as a Path.

    Raises:
        BopFormatError: naming the file: no or incomplete dataset.json, a shard whose
            sha256 differs from the manifest, a sample missing rgb / camera / gt, instance
            counts of gt, gt_info and masks that disagree, two samples for one image,
            or a non-empty out_dir.
        ShardError: a corrupt or truncated shard; SampleError: a bad sample (a link or
            unsafe member name, an oversize member, bad JSON, a NaN or non-rotation pose,
            depth_scale <= 0, masks of the wrong size), naming shard, key and member.

    Output paths are made only from integer scene / image ids and the manifest's split
    names (checked to be plain folder names), never from member names.
    """
    skipped = SkippedSamples(on_error)
    dataset, out = Path(dataset_dir), Path(out_dir)
    manifest_file = manifest_path(dataset)
    try:
        manifest = read_manifest(dataset)
    except (FileNotFoundError, ValueError) as exc:
        raise BopFormatError(str(exc)) from exc
    if manifest.get("state") != "complete":
        raise BopFormatError(
            f"{manifest_file}: state is {manifest.get('state')!r}, not 'complete'; finish (resume) the render first"
        )
    shards = manifest.get("shards")
    if not isinstance(shards, dict) or not shards:
        raise BopFormatError(f"{manifest_file}: 'shards' lists no shards")
    models = dataset / "models"
    if not (models / "models_info.json").is_file():
        raise BopFormatError(f"{models / 'models_info.json'}: missing (export needs the dataset's models)")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise BopFormatError(f"{out}: exists and is not empty; export into a new folder")

    tmp = temp_path(out)
    tmp.mkdir(parents=True)
    try:
        scenes: dict[tuple[str, int], _Scene] = {}
        ordered = sorted(shards.items(), key=lambda kv: (str(kv[1].get("split", "")), int(kv[1]["shard_index"])))
        for rel, record in ordered:
            path = dataset / rel
            if Path(rel).is_absolute() or ".." in Path(rel).parts:
                raise BopFormatError(f"{manifest_file}: shard path {rel!r} leaves the dataset folder")
            if not path.is_file():
                raise BopFormatError(f"{path}: missing (listed in {manifest_file})")
            if sha256_file(path) != record.get("sha256"):
                raise BopFormatError(f"{path}: sha256 differs from {manifest_file}; the shard is damaged, re-render it")
            split = str(record.get("split", ""))
            if split and not re.fullmatch(r"[A-Za-z0-9_\-]+", split):
                raise BopFormatError(f"{manifest_file}: {rel}: split {split!r} is not a plain folder name")
            split_out = tmp / split if split else tmp
            for position, (key, fields) in enumerate(iter_shard(path, skipped.handle)):
                default_ids = (int(record["shard_index"]), position)
                try:
                    _export_sample(scenes, split_out, split, key, fields, f"{path}:{key}", default_ids)
                except SampleError as exc:
                    skipped.handle(exc)
        for scene in scenes.values():
            _write_export_file(scene.folder / "scene_gt.json", _bop_scene_json(scene.gt))
            _write_export_file(scene.folder / "scene_camera.json", _bop_scene_json(scene.camera))
            if scene.gt_info:
                _write_export_file(scene.folder / "scene_gt_info.json", _bop_scene_json(scene.gt_info))
        shutil.copytree(models, tmp / "models")
        if skipped:
            print(f"synthgen export-bop: {skipped.summary()}", file=sys.stderr)
        if out.exists():
            out.rmdir()
        tmp.replace(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
