"""OBJ (+MTL), GLB and glTF files -> Parts, through trimesh.

Colour: a glTF material's base colour is its factor (linear) times its texture; COLOR_0
vertex colours are linear; an OBJ's map_Kd image wins over its Kd colour (taken as sRGB).
An OBJ whose MTL or map_Kd image is missing or unreadable imports without that colour,
with a warning naming the file (trimesh itself is silent about it).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.assets.exchange.parts import Part, first_line, image_rgb
from synthgen.assets.mesh import MeshInputError
from synthgen.core.colour import linear_to_srgb_u8, srgb_to_linear

__all__ = ["read_obj_gltf_parts"]

log = logging.getLogger(__name__)


def _warn_unreadable_obj_textures(path: Path) -> None:
    """Warn about each MTL or map_Kd image an OBJ names that is missing or not an image.

    trimesh imports such an OBJ silently without the texture (Kd colour or grey), so
    the user would only find out from grey renders.
    """
    from PIL import Image, UnidentifiedImageError

    mtl_names = []
    with open(path, "rb") as fh:
        for raw in fh:
            if raw.startswith(b"mtllib"):
                mtl_names += raw.decode("utf-8", "replace").split()[1:]
    for mtl_name in mtl_names:
        mtl = path.parent / mtl_name
        if not mtl.is_file():
            log.warning(
                "%s: material library %s not found beside it; importing without its colours and textures",
                path,
                mtl,
            )
            continue
        for line in mtl.read_text(errors="replace").splitlines():
            tok = line.split()
            if len(tok) < 2 or tok[0] != "map_Kd":
                continue
            image_path = mtl.parent / tok[-1]  # options (-s, -o ...) come before the file name
            why = "not found" if not image_path.is_file() else None
            if why is None:
                try:
                    with Image.open(image_path) as image:
                        image.load()
                except (OSError, UnidentifiedImageError, ValueError) as exc:
                    why = f"not a readable image ({first_line(exc)})"
            if why is not None:
                log.warning(
                    "%s: texture %s (map_Kd in %s) %s; importing without the texture "
                    "(put the image there and import again to keep it)",
                    path,
                    image_path,
                    mtl.name,
                    why,
                )


def _multiply_linear(texture: np.ndarray, factor_rgb: np.ndarray) -> np.ndarray:
    """sRGB texture times a linear RGB factor (glTF baseColorFactor), back to sRGB uint8."""
    return linear_to_srgb_u8(srgb_to_linear(texture) * np.asarray(factor_rgb, dtype=np.float64))


def _is_placeholder_image(image: Any) -> bool:
    """trimesh's stand-in for 'no image' (visual.material.color_image): 2x2 RGBA grey 100."""
    if image.size != (2, 2):
        return False
    arr = np.asarray(image.convert("RGBA"))
    return bool(np.all(arr == np.array([100, 100, 100, 255], dtype=np.uint8)))


def _trimesh_part(geom: Any, transform: np.ndarray, linear_colors: bool) -> Part:
    """A trimesh.Trimesh (with its scene transform) -> Part with its colour."""
    from trimesh.visual.material import PBRMaterial

    rot, shift = transform[:3, :3], transform[:3, 3]
    with np.errstate(invalid="ignore", over="ignore"):  # inf vertices: exchange.load refuses them by name
        vertices = np.asarray(geom.vertices, dtype=np.float64) @ rot.T + shift
    faces = np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3)
    if np.linalg.det(rot) < 0:  # a mirroring transform turns the winding inside out
        faces = faces[:, ::-1]
    part = Part(vertices, faces)
    visual = geom.visual
    kind = visual.kind
    if kind in ("vertex", "face"):
        rgb = np.asarray(visual.vertex_colors)[:, :3]
        part.colors = linear_to_srgb_u8(rgb / 255.0) if linear_colors else rgb.astype(np.uint8)
        return part
    if kind != "texture":
        return part
    material = visual.material
    uv = None if visual.uv is None else np.asarray(visual.uv, dtype=np.float64)
    if isinstance(material, PBRMaterial):  # glTF: colour = factor (linear) * texture
        image = material.baseColorTexture
        factor = None if material.baseColorFactor is None else np.asarray(material.baseColorFactor)[:3] / 255.0
        if image is not None and not _is_placeholder_image(image) and uv is not None and len(uv) == len(vertices):
            texture = image_rgb(image)
            if factor is not None and not np.allclose(factor, 1.0):
                texture = _multiply_linear(texture, factor)
            part.uv, part.texture = uv, texture
        elif factor is not None:
            part.colors = np.broadcast_to(linear_to_srgb_u8(factor), (len(vertices), 3)).copy()
        return part
    # OBJ (SimpleMaterial): map_Kd wins; Kd (taken as sRGB) when there is no image.
    image = getattr(material, "image", None)
    if image is not None and not _is_placeholder_image(image) and uv is not None and len(uv) == len(vertices):
        part.uv, part.texture = uv, image_rgb(image)
    elif getattr(material, "diffuse", None) is not None:
        part.colors = np.broadcast_to(np.asarray(material.diffuse)[:3].astype(np.uint8), (len(vertices), 3)).copy()
    return part


def read_obj_gltf_parts(path: Path) -> list[Part]:
    """OBJ (+MTL), GLB and glTF through trimesh, vertices kept as stored (no merging)."""
    import trimesh

    if path.suffix.lower() == ".obj":
        _warn_unreadable_obj_textures(path)
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many kinds for a malformed file
        raise MeshInputError(
            f"{path}: could not read it as {path.suffix.lower()} ({type(exc).__name__}: {first_line(exc)}); "
            "the file is damaged or of another format: export it again"
        ) from exc
    linear = path.suffix.lower() in (".glb", ".gltf")
    if isinstance(loaded, trimesh.Trimesh):
        return [_trimesh_part(loaded, np.eye(4), linear)]
    if not isinstance(loaded, trimesh.Scene):  # a point cloud or lines: merge_parts says "no triangles"
        return []
    parts = []
    for node in loaded.graph.nodes_geometry:
        transform, geom_name = loaded.graph[node]
        geom = loaded.geometry.get(geom_name)
        if isinstance(geom, trimesh.Trimesh):
            parts.append(_trimesh_part(geom, np.asarray(transform, dtype=np.float64), linear))
    return parts
