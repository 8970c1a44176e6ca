"""bop-webdataset shards: one Sample -> tar members, an atomic shard writer, a reader.

The format is the BOP toolkit's (bop_toolkit_lib/dataset/bop_webdataset.py; docs/architecture.md,
"Dataset on disk"). Members of sample KEY, in this order:

    KEY.rgb.jpg | KEY.rgb.png   uint8 sRGB image (KEY.gray.tiff: an 8-bit gray image imported
                                from BOP's gray cameras, ITODD; decoded as 3 equal channels)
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
import math
import os
import re
import tarfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.files import fsync_dir, temp_path
from synthgen.dataset import bop_io

__all__ = [
    "DEFAULT_MAX_MEMBER_MB",
    "IMAGE_MEMBERS",
    "MEMBER_ORDER",
    "ON_ERROR",
    "ROTATION_ATOL",
    "DecodedSample",
    "SampleError",
    "ShardError",
    "ShardRecord",
    "ShardWriter",
    "SkippedSamples",
    "decode_sample",
    "iter_shard",
    "max_member_bytes",
    "read_shard",
    "sample_members",
    "sha256_file",
]

MEMBER_ORDER = (
    "rgb.jpg", "rgb.png", "gray.tiff", "depth.png", "camera.json", "gt.json", "gt_info.json",
    "mask.json", "mask_visib.json", "synthgen.json",
)  # fmt: skip
IMAGE_MEMBERS = ("rgb.jpg", "rgb.png", "gray.tiff")  # the image of a sample; gray.tiff: BOP's gray cameras (ITODD)
_KEY_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
_BLOCK = tarfile.BLOCKSIZE
DEFAULT_MAX_MEMBER_MB = 256  # one member's cap unless SYNTHGEN_MAX_MEMBER_MB says otherwise
# How far a stored cam_R_m2c may be from a rotation: max |R R^T - I| and |det R - 1|. A matrix whose
# entries are each off by at most e has max |R R^T - I| <= 2 sqrt(3) e + 3 e^2 and |det R - 1| <=
# 3 sqrt(3) e + O(e^2) (first order: tr(R^T E), each row of R summing to <= sqrt(3) in |.|). BOP
# publishes rotations to 6 decimals (e = 5e-7: <= 2.6e-6), but some splits carry more than their
# rounding from their source annotations (LM-O: up to 2.2e-4, det 1.00031). So the bound says
# "clearly not a rotation": 1e-2 accepts entries off by up to 1e-2 / (3 sqrt(3)) = 1.9e-3, 3,800
# times BOP's 6-decimal rounding and 30 times LM-O's largest, and refuses every layout or unit
# mistake (a reflection: det -1; a scaled matrix; numbers of a 3x4 or 4x4 read as 3x3: off by >= 0.1).
ROTATION_ATOL = 1e-2
ON_ERROR = ("raise", "skip")


class ShardError(ValueError):
    """A shard or a sample in it is corrupt, truncated or incomplete (the message names which)."""


class SampleError(ShardError):
    """One sample of a shard is bad; the rest of the shard can still be read.

    Attributes:
        shard: the shard file (or the source that names it), or None.
        key: the sample key, or None when the member has no KEY.EXT name.
        member: the member or field at fault ("gt.json", "000001.rgb.jpg"), or None.
        instance: the 0-based index into gt.json where it applies, or None.
    """

    def __init__(
        self,
        message: str,
        shard: str | None = None,
        key: str | None = None,
        member: str | None = None,
        instance: int | None = None,
    ):
        super().__init__(message)
        self.shard, self.key, self.member, self.instance = shard, key, member, instance


OnError = Callable[[ShardError], None]


class SkippedSamples:
    """What readers do with a bad sample or shard: raise it, or skip it and count it.

    `handle` is the `on_error` of `iter_shard`; callers also pass it the SampleError of a
    sample that does not decode. Under "skip" a SampleError counts one sample and any
    other ShardError one shard cut short (its remaining samples are not read).

    Args:
        on_error: "raise" or "skip" (ON_ERROR).
        examples: how many messages to keep for `summary`.
    """

    def __init__(self, on_error: str = "raise", examples: int = 3):
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error: {on_error!r} (expected one of {', '.join(ON_ERROR)})")
        self.on_error = on_error
        self.samples = 0
        self.shards = 0
        self.messages: list[str] = []
        self._examples = int(examples)

    def handle(self, error: ShardError) -> None:
        """Raise `error` under "raise"; else count it and keep its message."""
        if self.on_error == "raise":
            raise error
        if isinstance(error, SampleError):
            self.samples += 1
        else:
            self.shards += 1
        if len(self.messages) < self._examples:
            self.messages.append(str(error))

    def __bool__(self) -> bool:
        return bool(self.samples or self.shards)

    def summary(self) -> str:
        """One line: what was skipped and the first messages ("" when nothing was)."""
        if not self:
            return ""
        parts = [f"{self.samples} bad sample{'s' * (self.samples != 1)}"] if self.samples else []
        if self.shards:
            parts.append(f"the rest of {self.shards} corrupt shard{'s' * (self.shards != 1)}")
        return f"skipped {' and '.join(parts)} (--on-error skip); first: " + " | ".join(self.messages)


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
            try:
                if not self._fh.closed:
                    self._fh.close()  # its flush raises again on a full disk
            except OSError:
                pass
            finally:
                self.tmp_path.unlink(missing_ok=True)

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


def max_member_bytes() -> int:
    """The size cap of one tar member: SYNTHGEN_MAX_MEMBER_MB (MiB) or 256 MiB.

    Raises:
        ValueError: SYNTHGEN_MAX_MEMBER_MB is not a positive number.
    """
    text = os.environ.get("SYNTHGEN_MAX_MEMBER_MB", "")
    if not text:
        return DEFAULT_MAX_MEMBER_MB << 20
    try:
        megabytes = float(text)
    except ValueError:
        megabytes = math.nan
    if not (math.isfinite(megabytes) and megabytes > 0):
        raise ValueError(f"SYNTHGEN_MAX_MEMBER_MB={text!r}: expected a positive number of MiB, e.g. 256")
    return int(megabytes * (1 << 20))


def _unsafe_name(name: str) -> str | None:
    """Why a member name could point outside a folder it were extracted to, or None."""
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        return "is an absolute path"
    if "\\" in name or "\x00" in name:
        return "has a backslash or NUL byte"
    if ".." in name.split("/"):
        return "has a '..' component"
    return None


def _member_problem(info: tarfile.TarInfo, limit: int) -> str | None:
    """Why a member is not a plain sample file (its data is never read then), or None."""
    unsafe = _unsafe_name(info.name)
    if unsafe:
        return f"unsafe member name: {unsafe} (shards hold only KEY.EXT names)"
    if info.issym() or info.islnk():
        kind = "symlink" if info.issym() else "hardlink"
        return f"is a {kind} to {info.linkname!r} (shards hold only regular files; links are not followed)"
    if info.type not in (tarfile.REGTYPE, tarfile.AREGTYPE):
        return f"is a tar member of type {info.type!r}, not a regular file"
    if info.size > limit:
        return (
            f"is {info.size} bytes, over the cap of {limit} bytes ({limit / (1 << 20):g} MiB) per member "
            "(raise SYNTHGEN_MAX_MEMBER_MB if it is genuine)"
        )
    return None


def _tar_members(tar: tarfile.TarFile, path: Path, limit: int) -> Iterator[tuple[str, bytes | None, str | None]]:
    """(member name, data, None) of every regular file, (name, None, why) of a member that is
    not a plain sample file (link, device, unsafe name, over `limit` bytes: judged from its
    header, its data is never read); folders are passed over. Then checks the end-of-archive
    marker.
    """
    end, last = 0, "its start"
    try:
        for info in tar:
            if info.offset < end:  # a hostile size field could send tarfile backwards: stop, never loop
                raise tarfile.ReadError(f"member {info.name!r} starts before the end of {last!r}")
            problem = None if info.isdir() and not _unsafe_name(info.name) else _member_problem(info, limit)
            data = None
            if problem is None and info.isfile():
                data = tar.extractfile(info).read()
                if len(data) != info.size:
                    raise tarfile.ReadError(f"member {info.name} has {len(data)} of {info.size} bytes")
            end = info.offset_data + (-(-info.size // _BLOCK) * _BLOCK if info.isfile() else 0)
            last = info.name
            if problem is not None or data is not None:  # folders carry no sample data (WebDataset skips them too)
                yield info.name, data, problem
    except (tarfile.TarError, EOFError, OSError, ValueError, OverflowError) as exc:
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


def iter_shard(
    path: str | Path, on_error: OnError | None = None, max_bytes: int | None = None
) -> Iterator[tuple[str, dict[str, bytes]]]:
    """The samples of a shard, in file order, with Python's plain tarfile (nothing is extracted).

    Args:
        path: the shard file.
        on_error: called with each SampleError (a member that is a link or a device, has an
            unsafe or unsplittable name, is over the size cap, repeats, or splits its
            sample) and each ShardError (the tar is corrupt or truncated from some point
            on). When it returns, the bad sample is left out and reading goes on (after a
            ShardError, the shard ends there); None: raise. `SkippedSamples.handle` is one.
        max_bytes: the size cap of one member, checked from its header before its data is
            read; None: `max_member_bytes()` (SYNTHGEN_MAX_MEMBER_MB, default 256 MiB).

    Yields:
        (key, {"rgb.jpg": bytes, "camera.json": bytes, ...}) per sample: the same split
        of member names into key and field that WebDataset makes.

    Raises:
        ShardError: naming the file (SampleError: and the key and member), when it is not
            a tar, is truncated or corrupt, or has a bad member as above, and on_error
            is None or raises.
    """
    path = Path(path)
    limit = max_member_bytes() if max_bytes is None else int(max_bytes)

    def bad(error: ShardError) -> None:
        if on_error is None:
            raise error
        on_error(error)

    try:
        tar = tarfile.open(path, mode="r:")
    except (tarfile.TarError, EOFError, ValueError, OverflowError) as exc:
        bad(ShardError(f"{path}: not a readable tar ({exc})"))
        return
    with tar:
        key, fields, seen, dropped = None, {}, set(), None
        members = _tar_members(tar, path, limit)
        while True:
            try:
                name, data, problem = next(members)
            except StopIteration:
                break
            except ShardError as exc:
                bad(exc)
                return  # the last sample is incomplete or unverified: never yielded
            member_key, ext = _split_member_name(name)
            if problem is None and member_key is None:
                problem = "is not named KEY.EXT (e.g. 000003_000012.rgb.jpg)"
            if member_key != key:
                if key is not None and key != dropped:
                    yield key, fields
                key, fields = member_key, {}
                if problem is None and member_key in seen:
                    problem = f"comes after other samples' members: the members of {member_key!r} are not contiguous"
                seen.add(member_key)
            if problem is None and ext in fields:
                problem = "appears twice"
            if problem is not None:
                dropped = key
                bad(SampleError(f"{path}: {name!r}: {problem}", shard=str(path), key=key, member=name))
                continue
            if key != dropped:
                fields[ext] = data
        if key is not None and key != dropped:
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


def read_shard(path: str | Path, skipped: SkippedSamples | None = None) -> Iterator[DecodedSample]:
    """`iter_shard` + `decode_sample`: the decoded samples of a shard, errors naming file and key.

    skipped: where bad samples go (SkippedSamples("skip") counts and leaves them out);
    None: the first one raises.
    """
    skipped = SkippedSamples("raise") if skipped is None else skipped
    for key, fields in iter_shard(path, skipped.handle):
        try:
            decoded = decode_sample(fields, source=f"{path}:{key}", key=key)
        except SampleError as exc:
            skipped.handle(exc)
            continue
        yield decoded


def _png_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a PNG's IHDR chunk without decoding it, or None if it is no PNG."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")


def pose_problem(
    R: np.ndarray, t: np.ndarray, atol: float = ROTATION_ATOL, names=("cam_R_m2c", "cam_t_m2c")
) -> str | None:
    """Why (R (3, 3), t (3,)) is no rigid pose, or None: non-finite values, or R not a rotation
    (R R^T = I and det R = +1, each to `atol`; ROTATION_ATOL says why 1e-2). `names` name R and t
    in the message."""
    r_name, t_name = names
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return f"{r_name} or {t_name} has non-finite values (R {R.reshape(-1).tolist()}, t {t.tolist()})"
    error = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if error > atol or abs(det - 1.0) > atol:
        return (
            f"{r_name} {np.round(R.reshape(-1), 6).tolist()} is not a rotation "
            f"(max |R R^T - I| {error:.2g}, det {det:.6g}; expected orthonormal with det +1 to {atol:g}, "
            "which BOP's 6-decimal rotations meet by far: give R as 9 floats, 3x3 row-major, det +1)"
        )
    return None


# ----------------------------------------------------------------------------- decoding


@dataclass(frozen=True, slots=True)
class DecodedSample:
    """One sample as `decode_sample` decodes it: pixels, OpenCV camera frame, metres.

    The per-instance fields are in gt.json's order (N instances). gt_info, masks and
    masks_visib are None when the sample has no such member (e.g. imported BOP data,
    BOP test splits without masks), synthgen None without KEY.synthgen.json.

    Attributes:
        key: the sample key (the `key` argument, else __key__; None when neither names it).
        image: (H, W, 3) uint8 sRGB (a gray.tiff as 3 equal channels).
        depth: (H, W) float32 metres along the camera's z axis (0: no depth), or None
            without depth.png.
        K: (3, 3) float64 intrinsics in pixels, of `image`.
        depth_scale: float, mm per depth-PNG unit (BOP's definition), > 0.
        obj_ids: [int] (N), each instance's BOP object id.
        poses: [(R (3, 3) float64, t (3,) float64 metres)] (N), model -> camera.
        gt_info: [dict] (N), each instance's gt_info.json record (bbox_obj, bbox_visib,
            px_count_all, px_count_valid, px_count_visib, visib_fract), or None.
        masks: (N, H, W) bool full silhouettes clipped to the image, or None.
        masks_visib: (N, H, W) bool visible pixels, or None.
        synthgen: dict, the KEY.synthgen.json record (in_view_fract, instance ids, class
            names, the drawn SceneSpec, renderer info), or None.
    """

    key: str | None
    image: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    depth_scale: float
    obj_ids: list[int]
    poses: list[tuple[np.ndarray, np.ndarray]]
    gt_info: list[dict[str, Any]] | None
    masks: np.ndarray | None
    masks_visib: np.ndarray | None
    synthgen: dict[str, Any] | None


@dataclass(frozen=True)
class _SampleMembers:
    """One sample's members and how its errors name it: what decode_sample's steps read."""

    members: dict[str, Any]
    source: str
    key: str | None

    def fail(self, member: str, why: str, instance: int | None = None) -> SampleError:
        """The SampleError "SOURCE: MEMBER: [instance I: ]WHY"."""
        where = f"instance {instance}: " if instance is not None else ""
        shard = self.source.rpartition(":")[0] or None
        return SampleError(f"{self.source}: {member}: {where}{why}", shard, self.key, member, instance)

    def json(self, member: str, expected: type | tuple[type, ...], required: bool = True) -> Any:
        """The JSON value of `member`, of type `expected`; None when it is absent and not `required`."""
        if member not in self.members:
            if required:
                raise self.fail(member, "missing member (the shard is incomplete or not bop-webdataset)")
            return None
        try:
            value = json.loads(self.members[member])
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            raise self.fail(member, f"not valid JSON ({exc})") from exc
        if not isinstance(value, expected):
            kinds = expected if isinstance(expected, tuple) else (expected,)
            names = " or ".join(k.__name__ for k in kinds)
            raise self.fail(member, f"expected a JSON {names}, got {type(value).__name__}")
        return value


def _name_sample(members: dict[str, Any], source: str | None, key: str | None) -> _SampleMembers:
    """The key (default __key__, bytes decoded) and source (default __url__:__key__) of a sample."""
    if key is None:
        key = members.get("__key__")
    if isinstance(key, bytes):
        key = key.decode("utf-8", "replace")
    if source is None:
        url = members.get("__url__")
        source = f"{url}:{key}" if url else str(key or "<sample>")
    return _SampleMembers(members, source, key)


def _decode_rgb(sample: _SampleMembers) -> np.ndarray:
    """The image member (rgb.jpg, rgb.png or gray.tiff) as (H, W, 3) uint8."""
    rgb = next((m for m in IMAGE_MEMBERS if m in sample.members), "rgb.jpg")
    if rgb not in sample.members:
        raise sample.fail("rgb.jpg", "missing member (none of rgb.jpg, rgb.png, gray.tiff)")
    try:
        return _decode_image(sample.members[rgb])
    except Exception as exc:  # PIL raises many types for a corrupt image
        raise sample.fail(rgb, f"not a decodable image ({exc})") from exc


def _decode_camera(sample: _SampleMembers) -> tuple[np.ndarray, float]:
    """camera.json as (K (3, 3) float64, finite; depth_scale > 0, mm per depth-PNG unit)."""
    camera = sample.json("camera.json", dict)
    try:
        K, depth_scale = bop_io.camera_from_bop(camera)
    except (ValueError, TypeError, OverflowError) as exc:
        raise sample.fail("camera.json", str(exc)) from exc
    if not np.all(np.isfinite(K)):
        raise sample.fail("camera.json", f"cam_K {K.reshape(-1).tolist()} has non-finite values")
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        raise sample.fail(
            "camera.json", f"depth_scale {depth_scale!r}: expected a positive number of mm per depth-PNG unit"
        )
    return K, depth_scale


def _decode_depth(sample: _SampleMembers, depth_scale: float, size: tuple[int, int]) -> np.ndarray | None:
    """depth.png as (H, W) float32 metres, `size` (H, W) the image's; None without the member."""
    if "depth.png" not in sample.members:
        return None
    data = sample.members["depth.png"]
    stated = _png_size(data)
    if stated is not None and stated != size:  # before decoding: a tiny PNG may claim a huge size
        raise sample.fail("depth.png", f"is {stated}, the image is {size}")
    try:
        depth = bop_io.depth_from_png_u16(_decode_png_u16(data), depth_scale)
    except ValueError as exc:
        raise sample.fail("depth.png", str(exc)) from exc
    if depth.shape != size:
        raise sample.fail("depth.png", f"is {depth.shape}, the image is {size}")
    return depth


def _decode_gt(sample: _SampleMembers) -> tuple[list[int], list[tuple[np.ndarray, np.ndarray]]]:
    """gt.json as (obj_ids [int], poses [(R (3, 3), t (3,) metres)]), each pose a finite rotation."""
    obj_ids, poses = [], []
    for i, record in enumerate(sample.json("gt.json", list)):
        if not isinstance(record, dict):
            raise sample.fail("gt.json", f"expected a JSON object per instance, got {type(record).__name__}", i)
        for name in ("obj_id", "cam_R_m2c", "cam_t_m2c"):
            if name not in record:
                raise sample.fail("gt.json", f"no {name!r} (got keys {sorted(record)})", i)
        try:
            obj_ids.append(int(record["obj_id"]))
            R, t = bop_io.pose_from_bop(record["cam_R_m2c"], record["cam_t_m2c"])
        except (TypeError, ValueError, OverflowError) as exc:
            raise sample.fail("gt.json", str(exc), i) from exc
        problem = pose_problem(R, t)
        if problem:
            raise sample.fail("gt.json", problem, i)
        poses.append((R, t))
    return obj_ids, poses


def _decode_gt_info(sample: _SampleMembers) -> list[dict[str, Any]] | None:
    """gt_info.json as a list of one JSON object per instance; None without the member."""
    gt_info = sample.json("gt_info.json", list, required=False)
    for i, info in enumerate(gt_info or []):
        if not isinstance(info, dict):
            raise sample.fail("gt_info.json", f"expected a JSON object per instance, got {type(info).__name__}", i)
    return gt_info


def _decode_masks(sample: _SampleMembers, member: str, size: tuple[int, int]) -> np.ndarray | None:
    """mask.json or mask_visib.json as (N, H, W) bool, `size` (H, W) the image's; None without it.

    The member is {"0": RLE, ...} keyed by the index in gt.json (BOP's form, ours since
    format_version 2) or a bare list [RLE, ...] (format_version 1).
    """
    rles = sample.json(member, (list, dict), required=False)
    if rles is None:
        return None
    try:
        rles = bop_io.rles_from_bop(rles)
    except ValueError as exc:
        raise sample.fail(member, str(exc)) from exc
    masks = []
    for i, rle in enumerate(rles):
        stated = rle.get("size") if isinstance(rle, dict) else None
        if stated != list(size):  # before decoding: a hostile size would allocate H * W first
            raise sample.fail(member, f"RLE size {stated!r}, the image is [H, W] = {list(size)}", i)
        try:
            masks.append(bop_io.rle_to_mask(rle))
        except (ValueError, TypeError, OverflowError) as exc:
            raise sample.fail(member, str(exc), i) from exc
    return np.stack(masks) if masks else np.zeros((0, *size), dtype=bool)


def decode_sample(members: dict[str, Any], source: str | None = None, key: str | None = None) -> DecodedSample:
    """Decode one sample's members (from `iter_shard` or a WebDataset sample dict).

    The members are read in this order, and the first bad one raises: the image, camera.json,
    depth.png, gt.json, gt_info.json, mask.json, mask_visib.json, the instance counts of
    these, synthgen.json.

    Args:
        members: {"rgb.jpg": bytes, "camera.json": bytes, ...}; keys starting with "__"
            (WebDataset's __key__, __url__) are ignored except to name the sample.
        source: how errors name the sample, e.g. "out/shard-000000.tar:000000_000003"
            (default: from __url__ and __key__).
        key: the sample key to report (default: __key__).

    Returns:
        The DecodedSample (its docstring gives each field's shape, dtype, units and frame);
        gt_info, masks and masks_visib are None when the sample has no such member.

    Raises:
        SampleError: naming the sample and the member that is missing or corrupt (not
            JSON, a NaN or non-rotation pose, a depth_scale <= 0, an RLE whose size is not
            the image's or whose counts do not sum to H * W), or when the per-instance lists
            disagree in length or mask size. Never a KeyError, TypeError or JSONDecodeError.
    """
    sample = _name_sample(members, source, key)
    image = _decode_rgb(sample)
    size = image.shape[:2]
    K, depth_scale = _decode_camera(sample)
    depth = _decode_depth(sample, depth_scale, size)
    obj_ids, poses = _decode_gt(sample)
    gt_info = _decode_gt_info(sample)
    masks, masks_visib = _decode_masks(sample, "mask.json", size), _decode_masks(sample, "mask_visib.json", size)
    for member, part in (("gt_info.json", gt_info), ("mask.json", masks), ("mask_visib.json", masks_visib)):
        if part is not None and len(part) != len(poses):
            raise sample.fail(member, f"has {len(part)} instances, gt.json has {len(poses)}")
    return DecodedSample(
        key=sample.key,
        image=image,
        depth=depth,
        K=K,
        depth_scale=depth_scale,
        obj_ids=obj_ids,
        poses=poses,
        gt_info=gt_info,
        masks=masks,
        masks_visib=masks_visib,
        synthgen=sample.json("synthgen.json", dict, required=False),
    )
