"""The one place where metres become BOP units and back (docs/architecture.md, "Dataset on disk").

In memory synthgen works in metres; on disk it writes the BOP benchmark's units
(bop_toolkit_lib/inout.py and dataset/bop_webdataset.py):

    cam_R_m2c       9 floats, row-major, x_cam = R x_model + t
    cam_t_m2c       3 floats, millimetres
    depth PNG       uint16, depth_mm = png_value * depth_scale
    cam_K           9 floats, row-major, pixels
    models/         obj_XXXXXX.ply in millimetres, models_info.json in millimetres
    masks           COCO RLE, uncompressed, column-major (pycocotools' layout: counts
                    alternate runs of 0 and 1 starting with 0s, so the first count is the
                    number of leading zeros and may be 0)
    mask files      {"0": RLE, "1": RLE, ...} keyed by the instance's index in gt.json
                    (bop_imagewise.save_masks / io_load_masks); the bare list [RLE, ...]
                    of synthgen's format_version 1 is still read

Every function here returns plain Python types (lists, floats, ints) where the result
goes into JSON, so callers never need to convert numpy scalars.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.files import write_bytes_atomic, write_text_atomic
from synthgen.core.geometry import box_corners

__all__ = [
    "MM_PER_M",
    "UINT16_MAX",
    "box_corners_model",
    "camera_from_bop",
    "camera_to_bop",
    "depth_from_png_u16",
    "depth_to_png_u16",
    "mask_to_rle",
    "models_info_entry",
    "pose_from_bop",
    "pose_to_bop",
    "rle_to_mask",
    "rles_from_bop",
    "rles_to_bop",
    "symmetries_from_bop",
    "symmetries_to_bop",
    "write_models_folder",
]

MM_PER_M = 1000.0
UINT16_MAX = 65535


# ----------------------------------------------------------------------------- poses, camera


def pose_to_bop(R: np.ndarray, t_m: np.ndarray) -> tuple[list[float], list[float]]:
    """A model-to-camera pose in BOP units.

    Args:
        R: (3, 3) rotation, x_cam = R x_model + t.
        t_m: (3,) translation, metres.

    Returns:
        cam_R_m2c (9 floats, row-major) and cam_t_m2c (3 floats, millimetres).

    Raises:
        ValueError: wrong shapes or non-finite values.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t_m, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must be 3x3, got {R.shape}")
    if t.shape != (3,):
        raise ValueError(f"t must have shape (3,), got {t.shape}")
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ValueError(f"pose has non-finite values: R={R.tolist()}, t={t.tolist()}")
    return [float(x) for x in R.reshape(-1)], [float(x) for x in t * MM_PER_M]


def pose_from_bop(cam_R_m2c: Sequence[float], cam_t_m2c: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `pose_to_bop`: (3, 3) float64 R and (3,) float64 t in metres."""
    R = np.asarray(cam_R_m2c, dtype=np.float64)
    t = np.asarray(cam_t_m2c, dtype=np.float64)
    if R.size != 9:
        raise ValueError(f"cam_R_m2c must have 9 numbers (3x3 row-major), got {R.size}")
    if t.size != 3:
        raise ValueError(f"cam_t_m2c must have 3 numbers (mm), got {t.size}")
    return R.reshape(3, 3), t.reshape(3) / MM_PER_M


def camera_to_bop(K: np.ndarray, depth_scale: float) -> dict[str, Any]:
    """BOP camera record {"cam_K": [9 floats, row-major], "depth_scale": float}.

    depth_scale: millimetres per unit of the depth PNG (BOP's definition).
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    _check_depth_scale(depth_scale)
    return {"cam_K": [float(x) for x in K.reshape(-1)], "depth_scale": float(depth_scale)}


def camera_from_bop(camera: dict[str, Any]) -> tuple[np.ndarray, float]:
    """Inverse of `camera_to_bop`: (3, 3) float64 K and depth_scale (mm per PNG unit)."""
    if "cam_K" not in camera:
        raise ValueError(f"camera record has no 'cam_K' (got keys {sorted(camera)})")
    K = np.asarray(camera["cam_K"], dtype=np.float64)
    if K.size != 9:
        raise ValueError(f"cam_K must have 9 numbers (3x3 row-major), got {K.size}")
    return K.reshape(3, 3), float(camera.get("depth_scale", 1.0))


# ----------------------------------------------------------------------------- depth


def _check_depth_scale(depth_scale: float) -> None:
    if not (isinstance(depth_scale, int | float) and math.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be a positive number of mm per PNG unit, got {depth_scale!r}")


def _nice_scale_at_least(value: float) -> float:
    """The smallest of 1, 2, 2.5, 5 x 10^k that is >= value (a depth_scale to suggest)."""
    exponent = math.floor(math.log10(value))
    for k in (exponent, exponent + 1):
        for mantissa in (1.0, 2.0, 2.5, 5.0):
            candidate = round(mantissa * 10.0**k, 10)
            if candidate >= value:
                return candidate
    return round(10.0 ** (exponent + 2), 10)


def depth_to_png_u16(depth_m: np.ndarray, depth_scale: float = 0.1) -> np.ndarray:
    """Depth in metres -> the uint16 values of a BOP depth PNG.

    BOP: depth_mm = png_value * depth_scale, so png_value = round(depth_m * 1000 / depth_scale).
    The round trip is exact to depth_scale / 2000 m. 0 stays 0 (no object).

    Args:
        depth_m: (H, W) float, metres along the optical axis, 0 where nothing is seen.
        depth_scale: millimetres per PNG unit (0.1 -> 0.1 mm steps, up to 6.5535 m).

    Returns:
        (H, W) uint16.

    Raises:
        ValueError: a non-2-D array, negative / non-finite depth, or depth beyond what
            uint16 holds at this depth_scale (the message names the max depth and a
            depth_scale that fits).
    """
    _check_depth_scale(depth_scale)
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    if not np.isfinite(depth).all():
        raise ValueError("depth has NaN or infinite values (expected metres, 0 where nothing is seen)")
    if depth.size and depth.min() < 0:
        raise ValueError(f"depth has negative values (min {depth.min():.6g} m; expected >= 0)")
    values = np.rint(depth * (MM_PER_M / depth_scale))
    if values.size and values.max() > UINT16_MAX:
        max_m = float(depth.max())
        limit_m = UINT16_MAX * depth_scale / MM_PER_M
        needed = _nice_scale_at_least(max_m * MM_PER_M / UINT16_MAX)
        raise ValueError(
            f"depth up to {max_m:.4f} m does not fit a uint16 depth PNG at depth_scale={depth_scale} mm "
            f"(max {limit_m:.4f} m); use a larger depth_scale, e.g. {needed:g}"
        )
    return values.astype(np.uint16)


def depth_from_png_u16(arr: np.ndarray, depth_scale: float) -> np.ndarray:
    """BOP depth PNG values -> (H, W) float32 metres (0 stays 0).

    Raises:
        ValueError: a non-2-D or non-integer array, or a bad depth_scale.
    """
    _check_depth_scale(depth_scale)
    arr = np.asarray(arr)
    if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"depth PNG must be a 2-D integer (uint16) image, got {arr.dtype} {arr.shape}")
    return (arr.astype(np.float64) * (depth_scale / MM_PER_M)).astype(np.float32)


# ----------------------------------------------------------------------------- masks (COCO RLE)


def mask_to_rle(mask: np.ndarray) -> dict[str, Any]:
    """Uncompressed COCO RLE of a binary mask, as BOP writes it.

    The mask is flattened column-major (Fortran order, pycocotools' layout); counts
    alternate runs of 0s and 1s and always start with a run of 0s (0 when the first
    pixel is set).

    Args:
        mask: (H, W) bool (or 0/1) array.

    Returns:
        {"counts": [int, ...], "size": [H, W]}; the counts sum to H * W.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {mask.shape}")
    height, width = mask.shape
    size = [int(height), int(width)]
    if mask.size == 0:
        return {"counts": [], "size": size}
    mask = mask if mask.dtype == bool else mask.astype(bool)
    columns = np.flatnonzero(mask.any(axis=0))
    if columns.size == 0:
        return {"counts": [int(height * width)], "size": size}
    # Column-major, the columns outside [first, last] are runs of 0s before and after: only
    # the columns in between are flattened (a small object's mask is a few % of the image).
    first, last = int(columns[0]), int(columns[-1])
    flat = mask[:, first : last + 1].ravel(order="F")
    changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.diff(np.concatenate(([0], changes, [flat.size]))).tolist()
    if flat[0]:
        runs.insert(0, 0)
    runs[0] += first * height  # leading 0s: the empty columns before
    if not flat[-1]:
        runs[-1] += (width - 1 - last) * height  # trailing 0s: the empty columns after
    elif last < width - 1:
        runs.append((width - 1 - last) * height)
    return {"counts": [int(c) for c in runs], "size": size}


def rle_to_mask(rle: dict[str, Any]) -> np.ndarray:
    """Inverse of `mask_to_rle`: (H, W) bool.

    Raises:
        ValueError: compressed (string) counts, a bad size, negative counts, or counts
            that do not sum to H * W.
    """
    if not isinstance(rle, dict) or "counts" not in rle or "size" not in rle:
        raise ValueError(f"expected an RLE dict with 'counts' and 'size', got {type(rle).__name__}")
    counts, size = rle["counts"], rle["size"]
    if isinstance(counts, str | bytes):
        raise ValueError("compressed RLE counts are not supported (expected uncompressed: a list of ints)")
    if not (isinstance(size, list | tuple) and len(size) == 2 and all(int(s) >= 0 for s in size)):
        raise ValueError(f"RLE size must be [H, W], got {size!r}")
    height, width = int(size[0]), int(size[1])
    runs = np.asarray(counts, dtype=np.int64).reshape(-1)
    if runs.size and runs.min() < 0:
        raise ValueError(f"RLE counts must be >= 0, got min {runs.min()}")
    if int(runs.sum()) != height * width:
        raise ValueError(f"RLE counts sum to {int(runs.sum())}, expected H * W = {height} * {width} = {height * width}")
    values = (np.arange(runs.size) % 2).astype(bool)
    return np.repeat(values, runs).reshape((height, width), order="F")


def rles_to_bop(rles: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """A mask file (KEY.mask.json, KEY.mask_visib.json) as BOP writes it: {"0": RLE, "1": RLE, ...}.

    bop_imagewise.save_masks keys each RLE by the instance's index in gt.json; JSON makes
    the keys strings, and io_load_masks reads them back with int(k). No instances: {}.

    Args:
        rles: one RLE per instance, in gt.json order (from `mask_to_rle`).
    """
    return {str(i): rle for i, rle in enumerate(rles)}


def rles_from_bop(value: Any) -> list[dict[str, Any]]:
    """The RLEs of a parsed mask file, in gt.json order (inverse of `rles_to_bop`).

    Reads BOP's form {"0": RLE, "1": RLE, ...} (synthgen's format_version >= 2, bop_toolkit)
    and the bare list [RLE, ...] synthgen wrote in format_version 1. The RLEs themselves
    are not checked here (`rle_to_mask` does).

    Raises:
        ValueError: neither a JSON object nor a list, or object keys that are not the
            indices 0..N-1 of gt.json (one mask per instance), e.g. {"0": ..., "2": ...}.
    """
    if isinstance(value, list):
        return value
    if not isinstance(value, dict):
        raise ValueError(
            f'expected a JSON object {{"0": RLE, ...}} keyed by the index in gt.json, got {type(value).__name__}'
        )
    try:
        by_index = {int(k): v for k, v in value.items()}
    except ValueError:
        by_index = {}
    if len(by_index) != len(value) or sorted(by_index) != list(range(len(value))):
        shown = sorted(value)[:10]
        raise ValueError(
            f'instance keys must be the indices "0" .. "{len(value) - 1}" of gt.json (one mask per instance), '
            f"got {shown}{' ...' if len(value) > 10 else ''}"
        )
    return [by_index[i] for i in range(len(value))]


# ----------------------------------------------------------------------------- models


def symmetries_to_bop(info) -> dict[str, list]:
    """BOP models_info symmetry fields of an AssetInfo, lengths in millimetres.

    Returns:
        {"symmetries_discrete": [[16 floats, 4x4 row-major, translation in mm], ...],
         "symmetries_continuous": [{"axis": [3 floats], "offset": [3 floats, mm]}, ...]}
        (empty lists for an asymmetric object; BOP readers accept both absent and empty).
    """
    discrete = _scaled_transforms(
        info.symmetries_discrete,
        MM_PER_M,
        lambda i, n: f"{info.name}: symmetries_discrete[{i}]: expected 16 numbers, got {n}",
    )
    continuous = [
        {"axis": [float(a) for a in axis], "offset": [float(o) * MM_PER_M for o in offset]}
        for axis, offset in info.symmetries_continuous
    ]
    return {"symmetries_discrete": discrete, "symmetries_continuous": continuous}


def _scaled_transforms(transforms, scale: float, error) -> list[list[float]]:
    """4x4 row-major transforms (16 numbers each) with their translation multiplied by `scale`.

    error(i, n) is the message of the ValueError raised for transform i holding n numbers.
    """
    out = []
    for i, transform in enumerate(transforms):
        T = np.asarray(transform, dtype=np.float64).reshape(-1)
        if T.size != 16:
            raise ValueError(error(i, T.size))
        T = T.reshape(4, 4).copy()
        T[:3, 3] *= scale
        out.append([float(x) for x in T.reshape(-1)])
    return out


def box_corners_model(info: dict[str, Any]) -> np.ndarray:
    """(8, 3) float64 corners of a models_info entry's bounding box (mm on disk), model frame, metres.

    Corner order as synthgen.core.geometry.box_corners (BOX_EDGES joins them).
    """
    lo = np.array([info["min_x"], info["min_y"], info["min_z"]], dtype=np.float64) / MM_PER_M
    size = np.array([info["size_x"], info["size_y"], info["size_z"]], dtype=np.float64) / MM_PER_M
    return box_corners(lo, size)


def symmetries_from_bop(entry: dict[str, Any], where: str) -> dict[str, list]:
    """A models_info.json entry's symmetries (BOP form, mm) -> our metadata form (metres).

    The exact inverse of symmetries_to_bop: discrete transforms
    are 16 floats (4x4 row-major) whose translation is divided into metres; continuous
    ones keep their axis and get the offset in metres.

    Args:
        entry: one object's models_info record (symmetries_discrete / _continuous may be absent).
        where: quoted in errors, e.g. "models/models_info.json: 1".

    Raises:
        ValueError: naming `where`, the field and the expected form.
    """
    scale = 1.0 / MM_PER_M
    discrete = _scaled_transforms(
        entry.get("symmetries_discrete") or [],
        scale,
        lambda i, n: f"{where}: symmetries_discrete[{i}]: {n} numbers (expected 16, 4x4 row-major)",
    )
    continuous = []
    for i, c in enumerate(entry.get("symmetries_continuous") or []):
        if not isinstance(c, dict) or "axis" not in c or len(c["axis"]) != 3 or len(c.get("offset", [0, 0, 0])) != 3:
            raise ValueError(f"{where}: symmetries_continuous[{i}]: {c!r} (expected {{'axis': [3], 'offset': [3] mm}})")
        continuous.append(
            {"axis": [float(a) for a in c["axis"]], "offset": [float(o) * scale for o in c.get("offset", [0, 0, 0])]}
        )
    return {"discrete": discrete, "continuous": continuous}


def models_info_entry(info) -> dict[str, Any]:
    """The BOP models_info.json record of an AssetInfo, in millimetres.

    Fields: diameter, min_x, min_y, min_z, size_x, size_y, size_z,
    symmetries_discrete, symmetries_continuous (see `symmetries_to_bop`).
    """
    entry: dict[str, Any] = {"diameter": float(info.diameter) * MM_PER_M}
    for axis, lo in zip("xyz", info.bbox_min, strict=True):
        entry[f"min_{axis}"] = float(lo) * MM_PER_M
    for axis, size in zip("xyz", info.bbox_size, strict=True):
        entry[f"size_{axis}"] = float(size) * MM_PER_M
    entry.update(symmetries_to_bop(info))
    return entry


def _bop_ply_bytes(
    vertices_mm: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray,
    uv: np.ndarray | None,
    texture_name: str | None,
) -> bytes:
    """A binary PLY with BOP's property names: x y z (mm), texture_u texture_v when
    textured, red green blue."""
    from synthgen.assets.mesh import ply_bytes

    return ply_bytes(
        vertices_mm, faces, uv, colors, uv_names=("texture_u", "texture_v"),
        comment="synthgen BOP model, millimetres", texture_name=texture_name,
    )  # fmt: skip


def write_models_folder(out_dir: str | Path, registry, class_names: Iterable[str]) -> Path:
    """Write a BOP models folder: OUT/models/obj_{class_id:06d}.ply (mm) + models_info.json.

    Each PLY carries per-vertex colours (the asset's vertex colours, or its texture
    baked per vertex); textured assets also get texture_u/texture_v and their texture
    as obj_{class_id:06d}.png beside the PLY. models_info.json is keyed by str(class_id),
    ordered by class id. Every file is written atomically (synthgen.core.files).

    Args:
        out_dir: the dataset folder (models/ is created inside it).
        registry: a synthgen.assets.registry.AssetRegistry.
        class_names: the classes to write (duplicates ignored).

    Returns:
        The models folder.
    """
    from PIL import Image

    models = Path(out_dir) / "models"
    models.mkdir(parents=True, exist_ok=True)
    infos = sorted({registry.get(name).class_id: registry.get(name) for name in class_names}.items())
    models_info: dict[str, Any] = {}
    for class_id, info in infos:
        mesh = registry.mesh(info.name)
        stem = f"obj_{class_id:06d}"
        texture_name = None
        uv = None
        if mesh.texture is not None and mesh.uv is not None:
            texture_name, uv = f"{stem}.png", mesh.uv
            buf = io.BytesIO()
            Image.fromarray(mesh.texture).save(buf, format="PNG")
            write_bytes_atomic(models / texture_name, buf.getvalue())
        ply = _bop_ply_bytes(mesh.vertices * MM_PER_M, mesh.faces, mesh.vertex_rgb(), uv, texture_name)
        write_bytes_atomic(models / f"{stem}.ply", ply)
        models_info[str(class_id)] = models_info_entry(info)
    write_text_atomic(models / "models_info.json", json.dumps(models_info, indent=2) + "\n")
    return models
