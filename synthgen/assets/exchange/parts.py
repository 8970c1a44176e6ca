"""The pieces a mesh file is read into, and how they become one AssetMesh.

Every reader returns `Part`s: vertices in source units (world frame), faces and at most
one kind of colour (UVs + texture, or per-vertex sRGB). `merge_parts` applies the colour
rules of synthgen.assets.exchange (one shared texture is kept, anything else is baked to
vertex colours). The helpers here are shared by the readers: texture decoding and
bilinear sampling, splitting vertices along attribute seams, and quoting a third-party
exception in a one-line message.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.assets.mesh import AssetMesh, MeshInputError

__all__ = [
    "Part",
    "first_line",
    "image_rgb",
    "merge_parts",
    "read_texture",
    "sample_bilinear",
    "split_corners",
]

log = logging.getLogger(__name__)

_GREY = np.array([180, 180, 180], dtype=np.uint8)  # AssetMesh.vertex_rgb's default


@dataclass
class Part:
    """One piece of a file: vertices in source units (world frame), faces, colour."""

    vertices: np.ndarray  # (n, 3) float64
    faces: np.ndarray  # (m, 3) int64
    uv: np.ndarray | None = None  # (n, 2), origin bottom-left; set when `texture` is
    colors: np.ndarray | None = None  # (n, 3) uint8 sRGB
    texture: np.ndarray | None = None  # (H, W, 3) uint8 sRGB


def first_line(exc: BaseException) -> str:
    """An exception's message, first non-empty line only (USD and trimesh write pages)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0][:200] if lines else type(exc).__name__


def image_rgb(image: Any) -> np.ndarray:
    """A PIL image (any mode) -> (H, W, 3) uint8, alpha dropped."""
    return np.asarray(image.convert("RGB"), dtype=np.uint8)


def read_texture(tex_path: Path, mesh_path: Path) -> np.ndarray | None:
    """A texture file -> (H, W, 3) uint8, or None with a warning when it is not an image."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(tex_path) as image:
            return image_rgb(image)
    except (OSError, UnidentifiedImageError, ValueError) as exc:  # PIL: truncated or not an image
        log.warning(
            "%s: texture %s is not a readable image (%s); importing without the texture "
            "(replace the image and import again to keep it)",
            mesh_path,
            tex_path,
            first_line(exc),
        )
        return None


def sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup, uv (k, 2) origin bottom-left; outside [0, 1] repeats.

    Returns:
        (k, 3) uint8.
    """
    h, w = texture.shape[:2]
    uv = np.asarray(uv, dtype=np.float64)
    outside = (uv < 0.0) | (uv > 1.0)
    uv = np.where(outside, np.mod(uv, 1.0), uv)  # repeat, but keep 1.0 on the edge texel
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0i, y0i = np.clip(x0, 0, w - 1).astype(np.int64), np.clip(y0, 0, h - 1).astype(np.int64)
    x1i, y1i = np.clip(x0 + 1, 0, w - 1).astype(np.int64), np.clip(y0 + 1, 0, h - 1).astype(np.int64)
    t = texture.astype(np.float64)
    top = t[y0i, x0i] * (1 - fx) + t[y0i, x1i] * fx
    bottom = t[y1i, x0i] * (1 - fx) + t[y1i, x1i] * fx
    return np.clip(np.round(top * (1 - fy) + bottom * fy), 0, 255).astype(np.uint8)


def split_corners(corner_point: np.ndarray, corner_attrs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Merge triangle corners that share a point and every attribute value.

    Args:
        corner_point: (k,) int point index of each corner.
        corner_attrs: (k, d) float arrays, one per attribute that varies per corner.

    Returns:
        first: (n,) index of one corner for each new vertex; inverse: (k,) new vertex of
        each corner. Vertices are split exactly where an attribute differs (UV seams).
    """
    key = np.column_stack([corner_point.astype(np.float64), *corner_attrs])
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)


def merge_parts(parts: list[Part], path: Path) -> AssetMesh:
    """Concatenate parts into one AssetMesh (still in source units) by the colour rules of synthgen.assets.exchange.

    Raises:
        MeshInputError: no part has a face.
    """
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        raise MeshInputError(
            f"{path}: no triangles found (an empty file, a point cloud or lines): export the mesh with its faces"
        )
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets[:-1], strict=True)])
    textures = {}
    for p in parts:
        if p.texture is not None:
            textures.setdefault(
                hashlib.sha1(p.texture.tobytes() + bytes(str(p.texture.shape), "ascii")).digest(), p.texture
            )
    if len(textures) == 1 and all(p.texture is not None for p in parts):
        uv = np.concatenate([p.uv for p in parts])
        return AssetMesh(vertices, faces, uv=uv, texture=next(iter(textures.values())))
    if not textures and all(p.colors is None for p in parts):
        return AssetMesh(vertices, faces)
    if textures:
        log.info("%s: %d textures over %d parts: baked to vertex colours", path, len(textures), len(parts))
    colors = []
    for p in parts:
        if p.texture is not None:
            colors.append(sample_bilinear(p.texture, p.uv))
        elif p.colors is not None:
            colors.append(p.colors)
        else:
            colors.append(np.broadcast_to(_GREY, (len(p.vertices), 3)))
    return AssetMesh(vertices, faces, vertex_colors=np.concatenate(colors))
