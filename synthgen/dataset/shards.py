"""bop-webdataset shards: one Sample -> tar members, an atomic shard writer, a reader.

The format is the BOP toolkit's (bop_toolkit_lib/dataset/bop_webdataset.py; docs/architecture.md,
"Dataset on disk"). Members of sample KEY, in this order:

    KEY.rgb.jpg | KEY.rgb.png   uint8 sRGB image
    KEY.depth.png               uint16, depth_mm / depth_scale (optional)
    KEY.camera.json             {"cam_K": [9], "depth_scale": float}
    KEY.gt.json                 [{"obj_id", "cam_R_m2c": [9], "cam_t_m2c": [3] (mm)}, ...]
    KEY.gt_info.json            [{"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid",
                                  "px_count_visib", "visib_fract"}, ...]
    KEY.mask.json               {"0": COCO RLE, ...} full silhouette clipped to the image
    KEY.mask_visib.json         {"0": COCO RLE, ...} visible pixels
    KEY.synthgen.json           ours: in_view_fract, instance ids, class names, the drawn
                                SceneSpec, renderer info, background_skipped

The per-instance lists are all in the order of Sample.objects; the mask files key each
RLE by the instance's index in gt.json ("0", "1", ...), as bop_toolkit's
bop_imagewise.save_masks writes them and io_load_masks reads them (the reader here also
reads the bare lists of format_version 1). A key has no dots or
slashes: WebDataset splits a member name at the first dot of its basename, so
"000003_000012.rgb.jpg" is key "000003_000012", field "rgb.jpg". All unit conversion
goes through synthgen.dataset.bop_io; shard names, dataset.json and key_to_shard.json
through synthgen.dataset.manifest.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.files import fsync_dir, temp_path
from synthgen.dataset import bop_io

__all__ = [
    "MEMBER_ORDER",
    "ShardError",
    "ShardRecord",
    "ShardWriter",
    "decode_sample",
    "iter_shard",
    "read_shard",
    "sample_members",
    "sha256_file",
]

MEMBER_ORDER = (
    "rgb.jpg", "rgb.png", "depth.png", "camera.json", "gt.json", "gt_info.json",
    "mask.json", "mask_visib.json", "synthgen.json",
)  # fmt: skip
_KEY_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
_BLOCK = tarfile.BLOCKSIZE


class ShardError(ValueError):
    """A shard or a sample in it is corrupt, truncated or incomplete (the message names which)."""


@dataclass(frozen=True)
class ShardRecord:
    """A finished shard: file name, number of samples, size in bytes, sha256 (hex)."""

    name: str
    samples: int
    bytes: int
    sha256: str


# ----------------------------------------------------------------------------- encoding


def _check_key(key: str) -> None:
    if not isinstance(key, str) or not _KEY_RE.match(key):
        raise ValueError(
            f"sample key {key!r} must be letters, digits, '_' or '-' only (no dots: WebDataset splits "
            "member names at the first dot), e.g. '000003_000012'"
        )


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _json_bytes(obj: Any, member: str) -> bytes:
    try:
        text = json.dumps(obj, default=_plain, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{member}: cannot write as plain JSON: {exc}") from exc
    return text.encode("utf-8")


def _encode_image(image: np.ndarray, image_format: str, jpeg_quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    if image_format == "jpg":
        Image.fromarray(image).save(buf, format="JPEG", quality=int(jpeg_quality))
    else:
        Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def _encode_png_u16(values: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", values)
    if not ok:
        raise RuntimeError("OpenCV could not encode the depth PNG")
    return buf.tobytes()


def sample_members(
    key: str,
    sample,
    image_format: str = "jpg",
    jpeg_quality: int = 95,
    depth: bool = True,
    depth_scale: float = 0.1,
) -> dict[str, bytes]:
    """The tar members of one sample, {"KEY.rgb.jpg": bytes, ...}, in MEMBER_ORDER.

    Args:
        key: the sample key (letters, digits, '_' and '-'; no dots).
        sample: a synthgen.finish.produce.Sample (metres; converted here via bop_io).
        image_format: "jpg" or "png".
        jpeg_quality: 1..100, for "jpg".
        depth: write KEY.depth.png.
        depth_scale: mm per depth-PNG unit (0.1 -> up to 6.5535 m).

    Raises:
        ValueError: a bad key or format, inconsistent shapes, annotations that do not
            match the objects, or depth that does not fit the PNG at depth_scale.
    """
    _check_key(key)
    if image_format not in ("jpg", "png"):
        raise ValueError(f"image_format: {image_format!r} (expected 'jpg' or 'png')")
    image = np.asarray(sample.image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{key}: image must be (H, W, 3) uint8 sRGB, got {image.dtype} {image.shape}")
    height, width = image.shape[:2]
    by_id = {a.instance_id: a for a in sample.annotations}
    if len(by_id) != len(sample.annotations) or len(sample.annotations) != len(sample.objects):
        raise ValueError(
            f"{key}: {len(sample.objects)} objects but {len(sample.annotations)} annotations "
            f"(instance ids {sorted(by_id)}); expected one annotation per object"
        )
    missing = [o.instance_id for o in sample.objects if o.instance_id not in by_id]
    if missing:
        raise ValueError(f"{key}: objects with instance ids {missing} have no annotation")
    annotations = [by_id[o.instance_id] for o in sample.objects]
    for a in annotations:
        for name, m in (("mask", a.mask), ("mask_visib", a.mask_visib)):
            if np.shape(m) != (height, width):
                raise ValueError(
                    f"{key}: instance {a.instance_id}: {name} is {np.shape(m)}, image is {(height, width)}"
                )

    members: dict[str, bytes] = {}
    members[f"{key}.rgb.{image_format}"] = _encode_image(image, image_format, jpeg_quality)
    if depth:
        if np.shape(sample.depth) != (height, width):
            raise ValueError(f"{key}: depth is {np.shape(sample.depth)}, image is {(height, width)}")
        try:
            values = bop_io.depth_to_png_u16(sample.depth, depth_scale)
        except ValueError as exc:
            raise ValueError(f"{key}.depth.png: {exc}") from exc
        members[f"{key}.depth.png"] = _encode_png_u16(values)
    members[f"{key}.camera.json"] = _json_bytes(bop_io.camera_to_bop(sample.K, depth_scale), f"{key}.camera.json")
    gt = []
    for o in sample.objects:
        cam_R, cam_t = bop_io.pose_to_bop(o.R, o.t)
        gt.append({"obj_id": int(o.class_id), "cam_R_m2c": cam_R, "cam_t_m2c": cam_t})
    members[f"{key}.gt.json"] = _json_bytes(gt, f"{key}.gt.json")
    members[f"{key}.gt_info.json"] = _json_bytes([a.gt_info() for a in annotations], f"{key}.gt_info.json")
    for kind in ("mask", "mask_visib"):
        rles = [bop_io.mask_to_rle(getattr(a, kind)) for a in annotations]
        members[f"{key}.{kind}.json"] = _json_bytes(bop_io.rles_to_bop(rles), f"{key}.{kind}.json")
    ours = {
        "in_view_fract": [float(a.in_view_fract) for a in annotations],
        "instance_ids": [int(o.instance_id) for o in sample.objects],
        "class_names": [str(o.class_name) for o in sample.objects],
        "spec": sample.spec.to_dict(),
        "render": sample.render_info,
        "background_skipped": bool(sample.background_skipped),
    }
    members[f"{key}.synthgen.json"] = _json_bytes(ours, f"{key}.synthgen.json")
    return members


# ----------------------------------------------------------------------------- writing


class _HashingFile:
    """Write-only file wrapper that hashes and counts every byte it passes on."""

    def __init__(self, fh):
        self.fh = fh
        self.digest = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes) -> int:
        self.digest.update(data)
        self.size += len(data)
        return self.fh.write(data)


def _member_sort_key(ext: str) -> tuple[int, str]:
    return (MEMBER_ORDER.index(ext), "") if ext in MEMBER_ORDER else (len(MEMBER_ORDER), ext)


class ShardWriter:
    """Write one shard under a temporary name; rename it into place when complete.

    The tar is written to FOLDER/.NAME.tmp-PID-TOKEN (synthgen.core.files.temp_path, so it
    matches TEMP_GLOB and two writers never share it) and becomes FINAL_PATH only in
    `close()` (after fsync), so a killed run never leaves a half shard under the final name.
    Headers are deterministic (mtime 0, uid/gid 0, no user names, mode 0o644, USTAR)
    and each sample's members go in MEMBER_ORDER, so identical samples give
    byte-identical shards. As a context manager it closes on success and aborts
    (removes the temporary file) on an exception; `close()` may also be called inside
    the block, and the ShardRecord stays available as `.record`.
    """

    def __init__(self, final_path: str | Path):
        self.final_path = Path(final_path)
        self.tmp_path = temp_path(self.final_path)
        self.record: ShardRecord | None = None
        self._keys: set[str] = set()
        self._fh = open(self.tmp_path, "wb")
        self._out = _HashingFile(self._fh)
        self._tar: tarfile.TarFile | None = tarfile.open(fileobj=self._out, mode="w|", format=tarfile.USTAR_FORMAT)

    @property
    def samples(self) -> int:
        """Samples added so far."""
        return len(self._keys)

    def add(self, key: str, members: dict[str, bytes]) -> None:
        """Append one sample's members ({"KEY.EXT": bytes}, e.g. from `sample_members`).

        Raises:
            ValueError: a bad or repeated key, a member not named KEY.EXT, or non-bytes data.
            RuntimeError: the writer is already closed or aborted.
        """
        if self._tar is None:
            raise RuntimeError(f"{self.final_path}: ShardWriter is closed; cannot add {key!r}")
        _check_key(key)
        if key in self._keys:
            raise ValueError(f"{self.final_path}: sample key {key!r} added twice")
        items = []
        for name, data in members.items():
            if not name.startswith(key + ".") or len(name) == len(key) + 1 or "/" in name:
                raise ValueError(f"{self.final_path}: member {name!r} is not named {key}.EXT")
            if not isinstance(data, bytes | bytearray | memoryview):
                raise ValueError(f"{self.final_path}: member {name!r} is {type(data).__name__}, expected bytes")
            items.append((_member_sort_key(name[len(key) + 1 :]), name, bytes(data)))
        if not items:
            raise ValueError(f"{self.final_path}: sample {key!r} has no members")
        for _, name, data in sorted(items):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            info.mtime = 0
            info.mode = 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            info.type = tarfile.REGTYPE
            self._tar.addfile(info, io.BytesIO(data))
        self._keys.add(key)

    def close(self) -> ShardRecord:
        """Finish the tar, fsync, rename it to final_path; return its ShardRecord."""
        if self.record is not None:
            return self.record
        if self._tar is None:
            raise RuntimeError(f"{self.final_path}: ShardWriter was aborted; nothing to close")
        try:
            self._tar.close()
            self._tar = None
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            os.replace(self.tmp_path, self.final_path)
        except BaseException:
            self.abort()
            raise
        fsync_dir(self.final_path.parent)
        self.record = ShardRecord(self.final_path.name, len(self._keys), self._out.size, self._out.digest.hexdigest())
        return self.record

    def abort(self) -> None:
        """Drop the shard: close the file and remove the temporary name (idempotent)."""
        tar, self._tar = self._tar, None
        try:
            if tar is not None and not self._fh.closed:
                tar.close()  # flushes tarfile's buffer now, not at garbage collection into a closed file
        except OSError:
            pass  # the file is being dropped anyway (e.g. the disk is full)
        finally:
            if not self._fh.closed:
                self._fh.close()
        if self.tmp_path.exists():
            self.tmp_path.unlink()

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        elif self.record is None:
            self.close()


def sha256_file(path: str | Path, chunk_size: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk_size):
            digest.update(block)
    return digest.hexdigest()


# ----------------------------------------------------------------------------- reading


def _split_member_name(name: str) -> tuple[str | None, str | None]:
    """WebDataset's split: key = everything before the first dot of the basename."""
    folder, _, base = name.rpartition("/")
    stem, dot, ext = base.partition(".")
    if not dot or not stem or not ext:
        return None, None
    return (f"{folder}/{stem}" if folder else stem), ext


def _tar_members(tar: tarfile.TarFile, path: Path) -> Iterator[tuple[str, bytes]]:
    """(member name, data) of every regular file; then checks the end-of-archive marker."""
    end, last = 0, "its start"
    try:
        for info in tar:
            if info.isfile():
                data = tar.extractfile(info).read()
                if len(data) != info.size:
                    raise tarfile.ReadError(f"member {info.name} has {len(data)} of {info.size} bytes")
            end = info.offset_data + (-(-info.size // _BLOCK) * _BLOCK if info.isfile() else 0)
            last = info.name
            if info.isfile():  # folders and links carry no sample data (WebDataset skips them too)
                yield info.name, data
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise ShardError(f"{path}: truncated or corrupt tar after {last} ({exc}); re-render this shard") from exc
    # tarfile stops silently at a truncated header, so check the two zero blocks that end a tar
    with open(path, "rb") as fh:
        fh.seek(end)
        tail = fh.read(2 * _BLOCK)
    if len(tail) < 2 * _BLOCK or any(tail):
        raise ShardError(
            f"{path}: truncated tar: no end-of-archive marker after {last} (an interrupted write?); "
            "re-render this shard"
        )


def iter_shard(path: str | Path) -> Iterator[tuple[str, dict[str, bytes]]]:
    """The samples of a shard, in file order, with Python's plain tarfile.

    Yields:
        (key, {"rgb.jpg": bytes, "camera.json": bytes, ...}) per sample: the same split
        of member names into key and field that WebDataset makes.

    Raises:
        ShardError: naming the file, when it is not a tar, is truncated or corrupt,
            has a member not named KEY.EXT, or has a sample's members not together.
    """
    path = Path(path)
    try:
        tar = tarfile.open(path, mode="r:")
    except tarfile.TarError as exc:
        raise ShardError(f"{path}: not a readable tar ({exc})") from exc
    with tar:
        key, fields, seen = None, {}, set()
        for name, data in _tar_members(tar, path):
            member_key, ext = _split_member_name(name)
            if member_key is None:
                raise ShardError(f"{path}: member {name!r} is not named KEY.EXT")
            if member_key != key:
                if key is not None:
                    yield key, fields
                if member_key in seen:
                    raise ShardError(f"{path}: members of sample {member_key!r} are not contiguous (at {name!r})")
                seen.add(member_key)
                key, fields = member_key, {}
            if ext in fields:
                raise ShardError(f"{path}: member {name!r} appears twice")
            fields[ext] = data
        if key is not None:
            yield key, fields


def _decode_image(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def _decode_png_u16(data: bytes) -> np.ndarray:
    import cv2

    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise ValueError("not a decodable PNG")
    if arr.dtype != np.uint16 or arr.ndim != 2:
        raise ValueError(f"expected a single-channel uint16 PNG, got {arr.dtype} {arr.shape}")
    return arr


def read_shard(path: str | Path) -> Iterator[dict[str, Any]]:
    """`iter_shard` + `decode_sample`: the decoded samples of a shard, errors naming file and key."""
    for key, fields in iter_shard(path):
        yield decode_sample(fields, source=f"{path}:{key}", key=key)


def decode_sample(members: dict[str, Any], source: str | None = None, key: str | None = None) -> dict[str, Any]:
    """Decode one sample's members (from `iter_shard` or a WebDataset sample dict).

    Args:
        members: {"rgb.jpg": bytes, "camera.json": bytes, ...}; keys starting with "__"
            (WebDataset's __key__, __url__) are ignored except to name the sample.
        source: how errors name the sample, e.g. "out/shard-000000.tar:000000_000003"
            (default: from __url__ and __key__).
        key: the sample key to report (default: __key__).

    Returns:
        {"key", "image": (H, W, 3) uint8, "depth": (H, W) float32 metres or None,
         "K": (3, 3) float64, "depth_scale": float (mm per PNG unit),
         "obj_ids": [int], "poses": [(R (3, 3), t (3,) metres)], "gt_info": [dict],
         "masks", "masks_visib": (N, H, W) bool, "synthgen": dict or None}; gt_info, masks and
        masks_visib are None when the sample has no such member (e.g. imported BOP data). A
        mask member is {"0": RLE, ...} keyed by the index in gt.json (BOP's form, written
        since format_version 2) or a bare list [RLE, ...] (format_version 1).

    Raises:
        ShardError: naming the sample and the member that is missing or corrupt, or
            when the per-instance lists disagree in length or mask size.
    """
    if key is None:
        key = members.get("__key__")
    if isinstance(key, bytes):
        key = key.decode("utf-8", "replace")
    if source is None:
        url = members.get("__url__")
        source = f"{url}:{key}" if url else str(key or "<sample>")

    def fail(member: str, why: str) -> ShardError:
        return ShardError(f"{source}: {member}: {why}")

    def load_json(member: str, expected: type | tuple[type, ...], required: bool = True) -> Any:
        if member not in members:
            if required:
                raise fail(member, "missing member (the shard is incomplete or not bop-webdataset)")
            return None
        try:
            value = json.loads(members[member])
        except (ValueError, UnicodeDecodeError) as exc:
            raise fail(member, f"not valid JSON ({exc})") from exc
        if not isinstance(value, expected):
            kinds = expected if isinstance(expected, tuple) else (expected,)
            names = " or ".join(k.__name__ for k in kinds)
            raise fail(member, f"expected a JSON {names}, got {type(value).__name__}")
        return value

    rgb = "rgb.jpg" if "rgb.jpg" in members else "rgb.png"
    if rgb not in members:
        raise fail("rgb.jpg", "missing member (neither rgb.jpg nor rgb.png)")
    try:
        image = _decode_image(members[rgb])
    except Exception as exc:  # PIL raises many types for a corrupt image
        raise fail(rgb, f"not a decodable image ({exc})") from exc
    height, width = image.shape[:2]

    camera = load_json("camera.json", dict)
    try:
        K, depth_scale = bop_io.camera_from_bop(camera)
    except (ValueError, TypeError) as exc:
        raise fail("camera.json", str(exc)) from exc

    depth = None
    if "depth.png" in members:
        try:
            depth = bop_io.depth_from_png_u16(_decode_png_u16(members["depth.png"]), depth_scale)
        except ValueError as exc:
            raise fail("depth.png", str(exc)) from exc
        if depth.shape != (height, width):
            raise fail("depth.png", f"is {depth.shape}, the image is {(height, width)}")

    gt = load_json("gt.json", list)
    obj_ids, poses = [], []
    for i, record in enumerate(gt):
        try:
            obj_ids.append(int(record["obj_id"]))
            poses.append(bop_io.pose_from_bop(record["cam_R_m2c"], record["cam_t_m2c"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise fail("gt.json", f"instance {i}: {exc!r}") from exc
    gt_info = load_json("gt_info.json", list, required=False)

    def load_masks(member: str) -> np.ndarray | None:
        rles = load_json(member, (list, dict), required=False)
        if rles is None:
            return None
        try:
            rles = bop_io.rles_from_bop(rles)  # {"0": RLE, ...} (BOP, ours since v2) or [RLE, ...] (v1)
        except ValueError as exc:
            raise fail(member, str(exc)) from exc
        masks = []
        for i, rle in enumerate(rles):
            try:
                mask = bop_io.rle_to_mask(rle)
            except (ValueError, TypeError) as exc:
                raise fail(member, f"instance {i}: {exc}") from exc
            if mask.shape != (height, width):
                raise fail(member, f"instance {i}: mask is {mask.shape}, the image is {(height, width)}")
            masks.append(mask)
        return np.stack(masks) if masks else np.zeros((0, height, width), dtype=bool)

    # gt_info and masks are optional (BOP test splits without masks, imports that lack them): None then.
    masks, masks_visib = load_masks("mask.json"), load_masks("mask_visib.json")
    for member, part in (("gt_info.json", gt_info), ("mask.json", masks), ("mask_visib.json", masks_visib)):
        if part is not None and len(part) != len(gt):
            raise fail(member, f"has {len(part)} instances, gt.json has {len(gt)}")
    return {
        "key": key,
        "image": image,
        "depth": depth,
        "K": K,
        "depth_scale": depth_scale,
        "obj_ids": obj_ids,
        "poses": poses,
        "gt_info": gt_info,
        "masks": masks,
        "masks_visib": masks_visib,
        "synthgen": load_json("synthgen.json", dict, required=False),
    }
