"""Import a user's mesh file (OBJ, PLY, GLB/glTF, USD/USDZ) as an object class.

`read_mesh_file` turns any supported file into one `AssetMesh` in metres; `import_mesh`
runs the whole pipeline (read, clean, decimate, recentre, check, measure, sample model
points) and writes `INTO/NAME.yaml` + `INTO/NAME/` (docs/architecture.md, "Assets").

Colour rules, all formats:
    - Several parts (meshes, primitives, materials) are concatenated into one mesh, each
      with its world (scene-graph) transform applied.
    - One texture shared by every part is kept as the asset's texture with per-vertex UVs
      (vertices are split along UV seams). Otherwise, when the parts carry several
      textures, or textured and untextured parts are mixed, every part is baked to vertex
      colours: textures are sampled (bilinear) at the vertex UVs, constant material
      colours are copied; a part without any colour gets grey 180. Baking keeps only as
      much texture detail as there are vertices.
    - Colours are sRGB uint8. glTF base colour factors and COLOR_0, and USD displayColor /
      diffuseColor values, are linear by their specs and are converted to sRGB; PLY and
      OBJ vertex colours and OBJ Kd are taken as sRGB. Alpha is dropped.

Units rule: coordinates are multiplied by `UNITS_TO_METRES[units]`, except for a USD stage
that authors `metersPerUnit`: that value is authoritative and `units` is ignored (a
warning is logged when they disagree). A stage without an authored metersPerUnit uses
`units` (not USD's cm fallback), so every format follows the same flag and the tabletop
size check catches a wrong guess. The USD upAxis is not applied: the file's own axes
become the model frame, as for every other format.

USD specifics: every visible UsdGeom.Mesh that is not a guide (proxies only when there is
nothing else), instance proxies included, at the default time (else the first sample);
polygons fan-triangulated, holeIndices dropped, leftHanded orientation and mirroring
transforms re-wound to counter-clockwise; subdivision surfaces are taken as their cage.
Colour: a bound UsdPreviewSurface's diffuseColor texture (UsdUVTexture, through
UsdPrimvarReader / UsdTransform2d, also packed in a USDZ), else its authored constant
diffuseColor, else the displayColor primvar; materialBind GeomSubsets are honoured.

Cleaning never loses colour: vertices are merged only where position, UV and colour all
agree (so UV and colour seams stay split), pymeshlab removes duplicate and zero-area
faces and unreferenced vertices, and holes of up to 30 edges are closed on the welded
geometry with patch faces that reuse existing vertices (a patch takes its rim's UVs or
colours). Decimation (synthgen.assets.meshlab.decimate, the parameters the built-in
animals use) welds colour seams (one side's colour wins); textured meshes keep their UV
seams through pymeshlab's texture-aware quadric collapse.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.assets.measure import bounding_box, mesh_diameter, sample_model_points
from synthgen.assets.mesh import AssetMesh, MeshFileNotFoundError, MeshInputError
from synthgen.assets.registry import UNITS_TO_METRES, builtin_meta_dir, write_metadata
from synthgen.core.colour import linear_to_srgb_u8, srgb_to_linear
from synthgen.core.files import atomic_open, fsync_dir, temp_path

__all__ = [
    "SUPPORTED_SUFFIXES",
    "TABLETOP_DIAMETER_RANGE",
    "MeshFileNotFoundError",
    "MeshInputError",
    "import_mesh",
    "known_classes",
    "read_mesh_file",
]

log = logging.getLogger(__name__)

SUPPORTED_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".usd", ".usda", ".usdc", ".usdz")
TABLETOP_DIAMETER_RANGE = (0.005, 2.0)  # metres: what tabletop pose estimation can hold
_NAME_RE = re.compile(r"^[a-z0-9_]+$")
_FIRST_USER_CLASS_ID = 1000
_GREY = np.array([180, 180, 180], dtype=np.uint8)  # AssetMesh.vertex_rgb's default
_USD_UNITS = {1.0: "m", 0.01: "cm", 0.001: "mm"}


@dataclass
class _Part:
    """One piece of a file: vertices in source units (world frame), faces, colour."""

    vertices: np.ndarray  # (n, 3) float64
    faces: np.ndarray  # (m, 3) int64
    uv: np.ndarray | None = None  # (n, 2), origin bottom-left; set when `texture` is
    colors: np.ndarray | None = None  # (n, 3) uint8 sRGB
    texture: np.ndarray | None = None  # (H, W, 3) uint8 sRGB


@dataclass(frozen=True)
class _SourceUnits:
    """How the file's coordinates became metres."""

    scale: float  # metres per source unit
    label: str  # what the metadata's `units` records (one of UNITS_TO_METRES)
    stage_mpu: float | None  # a USD stage's authored metersPerUnit, else None


# ----------------------------------------------------------------------------- colour


def _image_rgb(image: Any) -> np.ndarray:
    """A PIL image (any mode) -> (H, W, 3) uint8, alpha dropped."""
    return np.asarray(image.convert("RGB"), dtype=np.uint8)


def _read_texture(tex_path: Path, mesh_path: Path) -> np.ndarray | None:
    """A texture file -> (H, W, 3) uint8, or None with a warning when it is not an image."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(tex_path) as image:
            return _image_rgb(image)
    except (OSError, UnidentifiedImageError, ValueError) as exc:  # PIL: truncated or not an image
        log.warning(
            "%s: texture %s is not a readable image (%s); importing without the texture "
            "(replace the image and import again to keep it)",
            mesh_path,
            tex_path,
            _first_line(exc),
        )
        return None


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
                    why = f"not a readable image ({_first_line(exc)})"
            if why is not None:
                log.warning(
                    "%s: texture %s (map_Kd in %s) %s; importing without the texture "
                    "(put the image there and import again to keep it)",
                    path,
                    image_path,
                    mtl.name,
                    why,
                )


def _sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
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


def _multiply_linear(texture: np.ndarray, factor_rgb: np.ndarray) -> np.ndarray:
    """sRGB texture times a linear RGB factor (glTF baseColorFactor), back to sRGB uint8."""
    return linear_to_srgb_u8(srgb_to_linear(texture) * np.asarray(factor_rgb, dtype=np.float64))


# ----------------------------------------------------------------------- vertex splits


def _split_corners(corner_point: np.ndarray, corner_attrs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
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


def _merge_parts(parts: list[_Part], path: Path) -> AssetMesh:
    """Concatenate parts into one AssetMesh (still in source units); see module doc."""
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
            colors.append(_sample_bilinear(p.texture, p.uv))
        elif p.colors is not None:
            colors.append(p.colors)
        else:
            colors.append(np.broadcast_to(_GREY, (len(p.vertices), 3)))
    return AssetMesh(vertices, faces, vertex_colors=np.concatenate(colors))


# ------------------------------------------------------------------ trimesh formats


def _is_placeholder_image(image: Any) -> bool:
    """trimesh's stand-in for 'no image' (visual.material.color_image): 2x2 RGBA grey 100."""
    if image.size != (2, 2):
        return False
    arr = np.asarray(image.convert("RGBA"))
    return bool(np.all(arr == np.array([100, 100, 100, 255], dtype=np.uint8)))


def _trimesh_part(geom: Any, transform: np.ndarray, linear_colors: bool) -> _Part:
    """A trimesh.Trimesh (with its scene transform) -> _Part with its colour."""
    from trimesh.visual.material import PBRMaterial

    rot, shift = transform[:3, :3], transform[:3, 3]
    with np.errstate(invalid="ignore", over="ignore"):  # inf vertices: _check_finite names them
        vertices = np.asarray(geom.vertices, dtype=np.float64) @ rot.T + shift
    faces = np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3)
    if np.linalg.det(rot) < 0:  # a mirroring transform turns the winding inside out
        faces = faces[:, ::-1]
    part = _Part(vertices, faces)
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
            texture = _image_rgb(image)
            if factor is not None and not np.allclose(factor, 1.0):
                texture = _multiply_linear(texture, factor)
            part.uv, part.texture = uv, texture
        elif factor is not None:
            part.colors = np.broadcast_to(linear_to_srgb_u8(factor), (len(vertices), 3)).copy()
        return part
    # OBJ (SimpleMaterial): map_Kd wins; Kd (taken as sRGB) when there is no image.
    image = getattr(material, "image", None)
    if image is not None and not _is_placeholder_image(image) and uv is not None and len(uv) == len(vertices):
        part.uv, part.texture = uv, _image_rgb(image)
    elif getattr(material, "diffuse", None) is not None:
        part.colors = np.broadcast_to(np.asarray(material.diffuse)[:3].astype(np.uint8), (len(vertices), 3)).copy()
    return part


def _read_trimesh_file(path: Path) -> list[_Part]:
    """OBJ (+MTL), GLB and glTF through trimesh, vertices kept as stored (no merging)."""
    import trimesh

    if path.suffix.lower() == ".obj":
        _warn_unreadable_obj_textures(path)
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many kinds for a malformed file
        raise MeshInputError(
            f"{path}: could not read it as {path.suffix.lower()} ({type(exc).__name__}: {_first_line(exc)}); "
            "the file is damaged or of another format: export it again"
        ) from exc
    linear = path.suffix.lower() in (".glb", ".gltf")
    if isinstance(loaded, trimesh.Trimesh):
        return [_trimesh_part(loaded, np.eye(4), linear)]
    if not isinstance(loaded, trimesh.Scene):  # a point cloud or lines: _merge_parts says "no triangles"
        return []
    parts = []
    for node in loaded.graph.nodes_geometry:
        transform, geom_name = loaded.graph[node]
        geom = loaded.geometry.get(geom_name)
        if isinstance(geom, trimesh.Trimesh):
            parts.append(_trimesh_part(geom, np.asarray(transform, dtype=np.float64), linear))
    return parts


def _ply_header(path: Path) -> tuple[bool, str | None]:
    """(has per-face texcoord lists, TextureFile name) from a PLY header."""
    head = path.read_bytes()[:65536]
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise MeshInputError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    element, face_texcoord, texture = None, False, None
    for line in head[:end].decode("ascii", "replace").splitlines():
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "element" and len(tok) > 1:
            element = tok[1]
        elif tok[0] == "property" and element == "face" and tok[-1] == "texcoord":
            face_texcoord = True
        elif tok[0] == "comment" and len(tok) > 2 and tok[1].lower() == "texturefile":
            texture = line.split(None, 2)[2].strip()
    return face_texcoord, texture


def _read_ply_file(path: Path) -> list[_Part]:
    """PLY: vertex colours (or face colours, averaged onto vertices), UVs + TextureFile.

    Vertices are kept exactly as stored. Per-face texcoord lists (MeshLab style) split
    vertices along the seams (trimesh's loader does it).
    """
    import trimesh
    from trimesh.exchange.ply import load_ply

    face_texcoord, texture_name = _ply_header(path)
    texture = None
    if texture_name:
        tex_path = path.parent / texture_name
        if tex_path.is_file():
            texture = _read_texture(tex_path, path)
        else:
            log.warning(
                "%s: TextureFile %s not found beside it; importing without the texture "
                "(put the image there and import again to keep it)",
                path,
                tex_path,
            )
    try:
        if face_texcoord:
            geom = trimesh.load(str(path), process=False)
            uv = None if getattr(geom.visual, "uv", None) is None else np.asarray(geom.visual.uv, dtype=np.float64)
            part = _Part(np.asarray(geom.vertices, dtype=np.float64), np.asarray(geom.faces, dtype=np.int64))
            if texture is not None and uv is not None:
                part.uv, part.texture = uv, texture
            return [part]
        with open(path, "rb") as fh:
            kw = load_ply(fh, resolver=None, fix_texture=False, skip_materials=True)
    except Exception as exc:  # trimesh raises many kinds for a malformed file
        raise MeshInputError(
            f"{path}: could not read it as PLY ({type(exc).__name__}: {_first_line(exc)}); "
            "the file is truncated or damaged: export it again"
        ) from exc
    vertices = np.asarray(kw.get("vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    polygons = np.asarray(kw.get("faces", np.zeros((0, 3))), dtype=np.int64)
    polygons = polygons.reshape(-1, 3) if polygons.size == 0 else polygons
    # trimesh leaves n-gons of one size as (m, k) (mixed sizes arrive triangulated): fan them
    fan = np.arange(1, polygons.shape[1] - 1)
    faces = np.stack(
        [np.repeat(polygons[:, 0], len(fan)), polygons[:, fan].ravel(), polygons[:, fan + 1].ravel()], axis=1
    )
    part = _Part(vertices, faces)
    visual = kw.get("visual")
    uv = getattr(visual, "uv", None)
    if texture is not None and uv is not None:
        part.uv, part.texture = np.asarray(uv, dtype=np.float64), texture
        return [part]
    vc, fc = kw.get("vertex_colors"), kw.get("face_colors")
    if vc is not None and len(vc) == len(vertices):
        part.colors = np.asarray(vc)[:, :3].astype(np.uint8)
    elif fc is not None and len(fc) == len(polygons):
        tm = trimesh.Trimesh(vertices, faces, face_colors=np.repeat(np.asarray(fc), len(fan), axis=0), process=False)
        part.colors = np.asarray(tm.visual.vertex_colors)[:, :3].astype(np.uint8)
    return [part]


# ------------------------------------------------------------------------------- USD


def _usd_source_attr(inp: Any) -> Any:
    """The attribute that produces a UsdShade input's value (a shader output or a value)."""
    attrs = inp.GetValueProducingAttributes()
    return attrs[0] if attrs else None


def _usd_connected_shader(inp: Any) -> Any:
    """The shader whose output drives `inp`, or None when `inp` is a plain value."""
    from pxr import UsdShade

    attr = _usd_source_attr(inp) if inp else None
    if attr is None or not UsdShade.Output.IsOutput(attr):
        return None
    return UsdShade.Shader(attr.GetPrim())


def _usd_shader_id(shader: Any) -> str:
    value = shader.GetIdAttr().Get() if shader else None
    return str(value) if value else ""


def _usd_read_texture(file_value: Any, path: Path) -> np.ndarray | None:
    """A UsdUVTexture's `file` asset (also inside a USDZ package) -> (H, W, 3) uint8."""
    import io

    from PIL import Image
    from pxr import Ar

    asset_path = getattr(file_value, "path", "") or ""
    resolved = getattr(file_value, "resolvedPath", "") or ""
    if "<UDIM>" in asset_path:
        log.warning("%s: UDIM texture %s not supported; using colours instead", path, asset_path)
        return None
    if not resolved:
        log.warning("%s: texture %r could not be resolved; using colours instead", path, asset_path)
        return None
    asset = Ar.GetResolver().OpenAsset(Ar.ResolvedPath(resolved))
    if asset is None:
        log.warning("%s: texture %s could not be opened; using colours instead", path, resolved)
        return None
    return _image_rgb(Image.open(io.BytesIO(bytes(asset.GetBuffer()))))


def _usd_material_colour(material: Any, path: Path) -> dict[str, Any]:
    """What a bound UsdPreviewSurface says about colour.

    Returns:
        {} (nothing usable), {"constant": (3,) linear}, or {"texture": (H, W, 3) uint8,
        "varname": st primvar name, "transform": (scale, rotation_deg, translation) or None}.
    """
    if not material:
        return {}
    shader = material.ComputeSurfaceSource()[0]
    if _usd_shader_id(shader) != "UsdPreviewSurface":
        return {}
    diffuse = shader.GetInput("diffuseColor")
    if not diffuse:
        return {}
    texture_shader = _usd_connected_shader(diffuse)
    if texture_shader is None:
        attr = _usd_source_attr(diffuse)
        if attr is None or not attr.HasAuthoredValue():
            return {}  # UsdPreviewSurface's fallback grey says nothing; displayColor may
        return {"constant": np.asarray(attr.Get(), dtype=np.float64)[:3]}
    if _usd_shader_id(texture_shader) != "UsdUVTexture":
        return {}
    file_input = texture_shader.GetInput("file")
    file_attr = _usd_source_attr(file_input) if file_input else None  # may come from a material input
    texture = _usd_read_texture(file_attr.Get() if file_attr is not None else None, path)
    if texture is None:
        return {}
    varname, transform = "st", None
    reader = _usd_connected_shader(texture_shader.GetInput("st"))
    if reader is not None and _usd_shader_id(reader) == "UsdTransform2d":

        def value(name: str, default: Any) -> Any:
            inp = reader.GetInput(name)
            attr = _usd_source_attr(inp) if inp else None
            got = attr.Get() if attr is not None else None
            return default if got is None else got

        transform = (
            np.asarray(value("scale", (1.0, 1.0)), dtype=np.float64),
            float(value("rotation", 0.0)),
            np.asarray(value("translation", (0.0, 0.0)), dtype=np.float64),
        )
        reader = _usd_connected_shader(reader.GetInput("in"))
    if reader is not None and _usd_shader_id(reader).startswith("UsdPrimvarReader"):
        inp = reader.GetInput("varname")
        attr = _usd_source_attr(inp) if inp else None
        if attr is not None and attr.Get():
            varname = str(attr.Get())
    return {"texture": texture, "varname": varname, "transform": transform}


def _usd_corner_values(
    primvar: Any, time: Any, n_points: int, corner_point: np.ndarray, corner_face: np.ndarray, n_faces: int
) -> np.ndarray | None:
    """A primvar expanded to one value per face corner, (k, d) float64, or None."""
    if not primvar or not primvar.HasValue():
        return None
    raw = primvar.ComputeFlattened(time)
    if raw is None:
        return None
    values = np.asarray(raw, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    interp = primvar.GetInterpolation()
    expected = {
        "constant": 1,
        "uniform": n_faces,
        "vertex": n_points,
        "varying": n_points,
        "faceVarying": len(corner_point),
    }
    if interp not in expected or len(values) < expected[interp]:
        log.warning(
            "primvar %s: %d values for %s interpolation (expected %s); ignored",
            primvar.GetName(),
            len(values),
            interp,
            expected.get(interp),
        )
        return None
    if interp == "constant":
        return np.broadcast_to(values[0], (len(corner_point), values.shape[1]))
    if interp == "uniform":
        return values[corner_face]
    if interp in ("vertex", "varying"):
        return values[corner_point]
    return values[: len(corner_point)]


def _usd_mesh_parts(prim: Any, xform_cache: Any, time: Any, path: Path) -> list[_Part]:
    """One UsdGeom.Mesh -> parts (one per bound material), world frame, stage units."""
    from pxr import UsdGeom, UsdShade

    mesh = UsdGeom.Mesh(prim)
    points = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    indices = mesh.GetFaceVertexIndicesAttr().Get(time)
    if points is None or counts is None or indices is None or len(points) == 0:
        return []
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    where = f"{path}: {prim.GetPath()}"
    if counts.sum() != len(indices):
        raise MeshInputError(
            f"{where}: faceVertexCounts sum to {counts.sum()} but there are {len(indices)} "
            "faceVertexIndices (expected equal)"
        )
    if len(indices) and (indices.min() < 0 or indices.max() >= len(points)):
        raise MeshInputError(f"{where}: faceVertexIndices outside 0..{len(points) - 1}")
    matrix = np.asarray(xform_cache.GetLocalToWorldTransform(prim), dtype=np.float64)  # row-vector convention
    world = points @ matrix[:3, :3] + matrix[3, :3]
    # Fan-triangulate every polygon, keeping corner ids so corner primvars follow.
    n_faces = len(counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    keep = counts >= 3
    holes = mesh.GetHoleIndicesAttr().Get(time)
    if holes is not None and len(holes):
        keep[np.asarray(holes, dtype=np.int64)[np.asarray(holes) < n_faces]] = False
    n_tri = np.where(keep, counts - 2, 0)
    tri_face = np.repeat(np.arange(n_faces), n_tri)
    fan = np.arange(len(tri_face)) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    c0 = starts[tri_face]
    tri_corners = np.stack([c0, c0 + fan + 1, c0 + fan + 2], axis=1)
    flip = (mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded) != (np.linalg.det(matrix[:3, :3]) < 0)
    if flip:
        tri_corners = tri_corners[:, ::-1]
    corner_face = np.repeat(np.arange(n_faces), counts)
    primvars = UsdGeom.PrimvarsAPI(prim)

    def corners(name: str) -> np.ndarray | None:
        return _usd_corner_values(primvars.GetPrimvar(name), time, len(points), indices, corner_face, n_faces)

    display = corners("displayColor")
    texcoord_names = [
        pv.GetPrimvarName() for pv in primvars.GetPrimvars() if pv.GetTypeName().role == "TextureCoordinate"
    ]
    # Material per face: the prim's binding, overridden by materialBind GeomSubsets.
    binding = UsdShade.MaterialBindingAPI(prim)
    materials = [binding.ComputeBoundMaterial()[0]]
    face_group = np.zeros(n_faces, dtype=np.int64)
    for subset in binding.GetMaterialBindSubsets():
        face_ids = np.asarray(subset.GetIndicesAttr().Get(time) or [], dtype=np.int64)
        face_group[face_ids[(face_ids >= 0) & (face_ids < n_faces)]] = len(materials)
        materials.append(UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()[0])
    parts = []
    for gi, material in enumerate(materials):
        tris = tri_corners[face_group[tri_face] == gi]
        if not len(tris):
            continue
        used = tris.reshape(-1)
        colour = _usd_material_colour(material, path)
        uv_c = col_c = None
        texture = None
        if "texture" in colour:
            uv_c = corners(colour["varname"])
            if uv_c is None:  # no primvar of that name: take the mesh's first texcoord primvar
                uv_c = next((c for c in map(corners, texcoord_names) if c is not None), None)
            if uv_c is None or uv_c.shape[1] != 2:
                log.warning(
                    "%s: texture bound but primvar %r missing or not 2D; using colours instead",
                    where,
                    colour["varname"],
                )
                uv_c = None
            else:
                texture = colour["texture"]
                if colour["transform"] is not None:
                    scale, rot_deg, shift = colour["transform"]
                    a = np.radians(rot_deg)
                    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
                    uv_c = (uv_c * scale) @ rot.T + shift
        if texture is None:
            if "constant" in colour:
                col_c = np.broadcast_to(colour["constant"], (len(indices), 3))
            elif display is not None and display.shape[1] >= 3:
                col_c = display[:, :3]
        attrs = [a[used] for a in (uv_c, col_c) if a is not None]
        first, inverse = _split_corners(indices[used], attrs)
        part = _Part(world[indices[used][first]], inverse.reshape(-1, 3))
        if texture is not None:
            part.uv, part.texture = np.asarray(uv_c[used][first], dtype=np.float64), texture
        elif col_c is not None:
            part.colors = linear_to_srgb_u8(col_c[used][first])
        parts.append(part)
    return parts


def _read_usd_file(path: Path) -> tuple[list[_Part], float | None]:
    """USD/USDA/USDC/USDZ: every visible, non-guide UsdGeom.Mesh, world transforms applied.

    Returns:
        parts in stage units, and the stage's authored metersPerUnit (None if unauthored).
    """
    from pxr import Tf, Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        raise MeshInputError(
            f"{path}: could not open it as a USD stage ({_first_line(exc)}); the file is damaged or of another format"
        ) from exc
    if stage is None:
        raise MeshInputError(f"{path}: could not open it as a USD stage (damaged or of another format)")
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage)) if UsdGeom.StageHasAuthoredMetersPerUnit(stage) else None
    if mpu is not None and not mpu > 0:
        raise MeshInputError(f"{path}: metersPerUnit {mpu} (expected a positive number)")
    time = Usd.TimeCode.EarliestTime()  # the default value, else the first time sample
    xform_cache = UsdGeom.XformCache(time)
    chosen = []
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        imageable = UsdGeom.Imageable(prim)
        if imageable.ComputeVisibility(time) == UsdGeom.Tokens.invisible:
            continue
        purpose = imageable.ComputePurpose()
        if purpose != UsdGeom.Tokens.guide:
            chosen.append((prim, purpose))
    if any(purpose != UsdGeom.Tokens.proxy for _, purpose in chosen):  # proxies stand in for render meshes
        chosen = [(prim, purpose) for prim, purpose in chosen if purpose != UsdGeom.Tokens.proxy]
    parts = []
    for prim, _ in chosen:
        parts += _usd_mesh_parts(prim, xform_cache, time, path)
    return parts, mpu


# ----------------------------------------------------------------------------- reading


def _unit_scale(units: str, path: Path) -> float:
    if units not in UNITS_TO_METRES:
        raise ValueError(f"{path}: --units {units!r} unknown (expected one of {', '.join(UNITS_TO_METRES)})")
    return UNITS_TO_METRES[units]


_FORMAT_OF_SUFFIX = {
    ".obj": ("obj",),
    ".ply": ("ply",),
    ".glb": ("glb",),
    ".gltf": ("gltf",),
    ".usd": ("usda", "usdc"),
    ".usda": ("usda",),
    ".usdc": ("usdc",),
    ".usdz": ("usdz",),
}
_FORMAT_NAMES = {
    "obj": "an OBJ (.obj)",
    "ply": "a PLY (.ply)",
    "glb": "a binary glTF (.glb)",
    "gltf": "a glTF JSON (.gltf)",
    "usda": "a USD text layer (.usda)",
    "usdc": "a USD crate (.usdc)",
    "usdz": "a zip archive (.usdz, or another zip)",
    "stl": "an STL (.stl, not supported)",
    "fbx": "an FBX (.fbx, not supported)",
    "binary": "binary data",
}
_OBJ_KEYWORDS = (b"v", b"vt", b"vn", b"f", b"o", b"g", b"s", b"usemtl", b"mtllib", b"l", b"p")


def _first_line(exc: BaseException) -> str:
    """An exception's message, first non-empty line only (USD and trimesh write pages)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0][:200] if lines else type(exc).__name__


def _sniff_format(path: Path) -> str | None:
    """What the first bytes of a file say it is (a key of _FORMAT_NAMES), or None.

    Magic numbers: 'ply', 'glTF', 'PXR-USDC', '#usda', zip's 'PK\\x03\\x04', FBX's
    'Kaydara FBX Binary'; STL by 'solid ... facet' or by its binary size rule
    (84 + 50 bytes per triangle); JSON by '{'; OBJ by its line keywords. Text that is
    none of these, or an empty file, is None (the reader decides).
    """
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(4096)
    magic = {b"ply": "ply", b"glTF": "glb", b"PXR-USDC": "usdc", b"#usda": "usda", b"PK\x03\x04": "usdz"}
    for prefix, fmt in magic.items():
        if head.startswith(prefix):
            return fmt
    if head.startswith(b"Kaydara FBX Binary"):
        return "fbx"
    if len(head) >= 84 and size == 84 + 50 * int.from_bytes(head[80:84], "little"):
        return "stl"
    text = head.lstrip()
    if text.startswith(b"solid") and b"facet" in head:
        return "stl"
    if text.startswith(b"{"):
        return "gltf"
    if b"\x00" in head:
        return "binary"
    words = [line.split()[0] for line in head.splitlines()[:-1] if line.split() and not line.startswith(b"#")]
    if words and all(w in _OBJ_KEYWORDS for w in words[:20]):
        return "obj"
    return None


def _check_source(path: Path) -> Path:
    """The mesh file exists, has a supported suffix and content that matches it.

    Raises:
        MeshFileNotFoundError: no such file.
        MeshInputError: unsupported suffix, or the content is of another format (or
            binary where text is expected, or lacks the format's magic number).
    """
    path = Path(path)
    if not path.is_file():
        raise MeshFileNotFoundError(f"{path}: mesh file not found (check the path)")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshInputError(
            f"{path}: unsupported mesh format {path.suffix!r} (supported: {', '.join(SUPPORTED_SUFFIXES)}); "
            "convert it, e.g. to .ply or .obj with MeshLab, Blender or trimesh"
        )
    found, expected = _sniff_format(path), _FORMAT_OF_SUFFIX[suffix]
    if found in expected:
        return path
    if found in (None, "binary") and expected[0] in ("ply", "glb", "usdc", "usdz"):
        raise MeshInputError(
            f"{path}: not {_FORMAT_NAMES[expected[0]]} file (it lacks the format's magic number): "
            "the file is damaged or of another format; export it again"
        )
    if found is None:
        return path  # text the sniffer does not know: the reader decides
    if found == "binary":
        raise MeshInputError(
            f"{path}: binary content, but {suffix} is a text format: the file is damaged or of another "
            "format; export it again"
        )
    right = next((sfx for sfx, fmts in _FORMAT_OF_SUFFIX.items() if fmts == (found,)), None)
    fix = f"rename it to {path.stem}{right}" if right else "convert it to one of " + ", ".join(SUPPORTED_SUFFIXES)
    raise MeshInputError(f"{path}: the content is {_FORMAT_NAMES[found]} file, not {suffix}: {fix}")


def _read(path: Path, units: str) -> tuple[AssetMesh, _SourceUnits]:
    """Read any supported file; vertices in metres (module doc: units rule)."""
    path = _check_source(path)
    scale = _unit_scale(units, path)
    suffix = path.suffix.lower()
    stage_mpu = None
    if suffix == ".ply":
        parts = _read_ply_file(path)
    elif suffix in (".obj", ".glb", ".gltf"):
        parts = _read_trimesh_file(path)
    else:
        parts, stage_mpu = _read_usd_file(path)
    source = _SourceUnits(scale, units, None)
    if stage_mpu is not None:
        label = next((u for m, u in _USD_UNITS.items() if abs(stage_mpu - m) <= 1e-9 * m), "m")
        if label != units:
            log.warning("%s: stage metersPerUnit %g overrides --units %s", path, stage_mpu, units)
        source = _SourceUnits(stage_mpu, label, stage_mpu)
    mesh = _merge_parts(parts, path)
    _check_finite(mesh, path)
    return mesh.transformed(scale=source.scale), source


def _check_finite(mesh: AssetMesh, path: Path) -> None:
    """Refuse NaN/inf vertices: dropping them would cut holes where the scan has its bug."""
    finite = np.isfinite(mesh.vertices).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise MeshInputError(
            f"{path}: {len(bad)} of {len(finite)} vertices have NaN or inf coordinates (first: vertex {bad[0]}); "
            "fix or re-export the mesh (NaNs often come from a failed normalisation or unit conversion)"
        )


def read_mesh_file(path: Path | str, units: str = "m") -> AssetMesh:
    """Read an OBJ, PLY, GLB/glTF or USD/USDA/USDC/USDZ file as one AssetMesh in metres.

    Args:
        path: the mesh file; its suffix picks the reader (SUPPORTED_SUFFIXES).
        units: length unit of the file's coordinates, one of UNITS_TO_METRES. A USD stage
            that authors metersPerUnit overrides it (module doc).

    Returns:
        The file's meshes concatenated in their world frame, scaled to metres, with one
        texture + per-vertex UVs or vertex colours (module doc: colour rules). Not
        recentred.

    Raises:
        MeshFileNotFoundError: the file does not exist.
        MeshInputError: unsupported suffix, content of another format, unreadable or
            empty file, NaN/inf vertices.
        ValueError: unknown units.
    """
    return _read(Path(path), units)[0]


# ---------------------------------------------------------------- clean and decimate


def _to_pymeshlab(mesh: AssetMesh) -> Any:
    """AssetMesh -> a pymeshlab.MeshSet holding it (vertex colours, vertex tex coords)."""
    from synthgen.assets.meshlab import import_pymeshlab

    pymeshlab = import_pymeshlab()

    kw: dict[str, Any] = {}
    if mesh.vertex_colors is not None:
        kw["v_color_matrix"] = np.column_stack([mesh.vertex_colors / 255.0, np.ones(len(mesh.vertices))])
    if mesh.uv is not None:
        kw["v_tex_coords_matrix"] = mesh.uv
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.faces.astype(np.int32), **kw))
    return ms


def _from_pymeshlab(ms: Any, like: AssetMesh, wedge_uv: bool = False) -> AssetMesh:
    """The current pymeshlab mesh -> AssetMesh with `like`'s kinds of attribute.

    Args:
        wedge_uv: read UVs from wedge tex coords (splitting vertices along seams) rather
            than from vertex tex coords.
    """
    cm = ms.current_mesh()
    vertices = np.asarray(cm.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(cm.face_matrix(), dtype=np.int64).reshape(-1, 3)
    colors = uv = None
    if like.vertex_colors is not None:
        colors = np.round(np.asarray(cm.vertex_color_matrix())[:, :3] * 255.0).astype(np.uint8)
    if like.uv is not None and wedge_uv:
        wedge = np.asarray(cm.wedge_tex_coord_matrix(), dtype=np.float64).reshape(-1, 2)
        first, inverse = _split_corners(faces.reshape(-1), [wedge])
        corner_vertex = faces.reshape(-1)[first]
        vertices, uv, faces = vertices[corner_vertex], wedge[first], inverse.reshape(-1, 3)
        colors = None if colors is None else colors[corner_vertex]
    elif like.uv is not None:
        uv = np.asarray(cm.vertex_tex_coord_matrix(), dtype=np.float64)
    return AssetMesh(vertices, faces, uv=uv, vertex_colors=colors, texture=like.texture)


def _merge_duplicate_vertices(mesh: AssetMesh) -> AssetMesh:
    """Merge vertices equal in position AND every attribute, so seams survive."""
    attrs = [a for a in (mesh.uv, mesh.vertex_colors) if a is not None]
    key = np.column_stack([mesh.vertices, *[np.asarray(a, dtype=np.float64) for a in attrs]])
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    if len(first) == len(mesh.vertices):
        return mesh
    return AssetMesh(
        mesh.vertices[first],
        inverse.reshape(-1)[mesh.faces],
        uv=None if mesh.uv is None else mesh.uv[first],
        vertex_colors=None if mesh.vertex_colors is None else mesh.vertex_colors[first],
        texture=mesh.texture,
    )


def _close_holes(mesh: AssetMesh, path: Path, max_hole_edges: int = 30) -> AssetMesh:
    """Close small holes (pymeshlab meshing_close_holes) on the welded geometry.

    The patch faces are mapped back onto one existing vertex per welded position, so no
    vertex, UV or colour is invented; a patch's colour comes from its rim.
    """
    from synthgen.assets.meshlab import import_pymeshlab

    pymeshlab = import_pymeshlab()

    key = np.round(mesh.vertices / 1e-9).astype(np.int64)  # the rule of AssetMesh.welded
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    welded_v, welded_f = mesh.vertices[first], inverse.reshape(-1)[mesh.faces]
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=welded_v, face_matrix=welded_f.astype(np.int32)))
    if not ms.get_topological_measures()["is_mesh_two_manifold"]:
        log.warning("%s: small holes not closed: the mesh has non-manifold edges or vertices", path)
        return mesh
    try:
        ms.meshing_close_holes(maxholesize=max_hole_edges, selfintersection=False)
    except pymeshlab.PyMeshLabException as exc:
        log.warning("%s: small holes not closed (%s)", path, _first_line(exc))
        return mesh
    out_v = ms.current_mesh().vertex_matrix()
    out_f = np.asarray(ms.current_mesh().face_matrix(), dtype=np.int64)
    m = len(welded_f)
    if len(out_v) != len(welded_v) or len(out_f) < m or not np.array_equal(out_f[:m], welded_f):
        log.warning("%s: holes not closed (pymeshlab reordered the mesh)", path)
        return mesh
    if len(out_f) == m:
        return mesh
    new_faces = first[out_f[m:]]
    log.warning(
        "%s: repaired: closed holes of up to %d edges with %d patch faces (--no-clean keeps them open)",
        path,
        max_hole_edges,
        len(new_faces),
    )
    return AssetMesh(
        mesh.vertices,
        np.concatenate([mesh.faces, new_faces]),
        uv=mesh.uv,
        vertex_colors=mesh.vertex_colors,
        texture=mesh.texture,
    )


def _clean(mesh: AssetMesh, path: Path) -> AssetMesh:
    """Remove duplicate vertices/faces, zero-area faces, unreferenced vertices; close holes.

    pymeshlab's own duplicate-vertex merge would weld UV and colour seams, so vertices are
    merged here only where position and attributes all agree; the face and vertex
    removals run in pymeshlab, which carries vertex colours and tex coords through them.
    """
    mesh = _merge_duplicate_vertices(mesh)
    ms = _to_pymeshlab(mesh)
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    n_before = len(mesh.faces)
    mesh = _from_pymeshlab(ms, mesh)
    if len(mesh.faces) < n_before and len(mesh.faces):
        log.warning(
            "%s: repaired: removed %d duplicate or zero-area faces of %d", path, n_before - len(mesh.faces), n_before
        )
    if not len(mesh.faces):
        raise MeshInputError(
            f"{path}: no faces left after removing duplicate and zero-area faces "
            "(every face is degenerate): export the mesh again"
        )
    return _close_holes(mesh, path)


def _decimate(mesh: AssetMesh, target_faces: int, path: Path) -> AssetMesh:
    """Quadric edge collapse to about `target_faces` faces (synthgen.assets.meshlab.decimate).

    Textured meshes use the texture-aware variant on wedge tex coords (seams kept);
    others are welded first, vertex colours riding along (at a colour seam one side's
    colour wins: decimation is lossy anyway).
    """
    from synthgen.assets.meshlab import decimate

    if target_faces >= len(mesh.faces):
        log.info("%s: %d faces already <= --decimate %d; not decimated", path, len(mesh.faces), target_faces)
        return mesh
    ms = _to_pymeshlab(mesh)
    textured = mesh.uv is not None and mesh.texture is not None
    if textured:
        ms.compute_texcoord_transfer_vertex_to_wedge()
    ms.meshing_remove_duplicate_vertices()  # textured: UVs now live on wedges, so seams survive the weld
    decimate(ms, target_faces, textured=textured)
    ms.meshing_remove_unreferenced_vertices()
    return _from_pymeshlab(ms, mesh, wedge_uv=textured)


# ------------------------------------------------------------------------------ checks


def _num(x: float) -> float:
    """A length rounded to 4 significant digits for messages (40.0, 0.04)."""
    return float(f"{x:.4g}")


def _check_tabletop(diameter_m: float, path: Path, source: _SourceUnits) -> None:
    """Raise ValueError suggesting the right unit when the object is not tabletop-sized."""
    lo, hi = TABLETOP_DIAMETER_RANGE
    if lo <= diameter_m <= hi:
        return
    d_src = diameter_m / source.scale
    fits = {u: d_src * s for u, s in UNITS_TO_METRES.items() if lo <= d_src * s <= hi}
    best = min(fits, key=lambda u: abs(np.log(fits[u] / 0.1))) if fits else None
    expected = f"expected {lo} to {hi} m"
    if source.stage_mpu is not None:
        head = (
            f"{path}: diameter {_num(d_src)} units x stage metersPerUnit {source.stage_mpu:g} = "
            f"{_num(diameter_m)} m is not a tabletop object ({expected}; metersPerUnit overrides --units)"
        )
        if best is None:
            raise MeshInputError(f"{head}; no metersPerUnit among 1, 0.01, 0.001 fits: check the file's scale")
        mpu = UNITS_TO_METRES[best]
        raise MeshInputError(
            f"{head}; fix the stage's metersPerUnit, e.g. {mpu:g} ({best}) would give {_num(fits[best])} m"
        )
    in_metres = f"{_num(diameter_m)} m, " if source.label != "m" else ""
    head = (
        f"{path}: diameter {_num(d_src)} {source.label} with --units {source.label} "
        f"is not a tabletop object ({in_metres}{expected})"
    )
    if best is None:
        raise MeshInputError(
            f"{head}; no --units among {', '.join(UNITS_TO_METRES)} brings it into range: check the file's scale"
        )
    raise MeshInputError(f"{head}; did you mean --units {best} ({_num(fits[best])} m)?")


def _check_surface(mesh: AssetMesh, path: Path) -> None:
    """Refuse a mesh whose faces all have zero area (also with clean=False)."""
    v = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    if not (area > 0).any():
        raise MeshInputError(
            f"{path}: all {len(area)} faces have zero area (degenerate: collinear or repeated vertices); "
            "export the mesh again"
        )


def _check_closed(mesh: AssetMesh, path: Path, name: str) -> None:
    """Accept an open or non-manifold mesh with a warning when the pipeline can use it; else refuse.

    What is not repaired (holes over 30 edges, non-manifold edges) stays: a repair would
    change the rendered surface (a big patch invents geometry, removing the faces at a
    non-manifold edge deletes real geometry, and splitting its vertices is undone by
    the welding every geometry user does). Such a mesh still works downstream:
    silhouettes draw every triangle when the mesh is not closed (synthgen.core.silhouette,
    closed=False, exact for open surfaces), and the pose sampler's exact collisions use
    a closed stand-in (synthgen.assets.measure.collision_proxy: trimesh repair, else the
    convex hull). That stand-in is built here, so a mesh it cannot make solid (a flat
    sheet) is refused at import rather than failing in the first render.

    Raises:
        MeshInputError: no collision proxy can be built.
    """
    import trimesh

    from synthgen.assets.measure import CollisionMeshError, collision_proxy

    vertices, faces = mesh.welded()
    tm = trimesh.Trimesh(vertices, faces, process=False)
    with np.errstate(invalid="ignore", divide="ignore"):  # trimesh's centre of mass of a flat mesh
        if tm.is_volume:
            return
    edges = np.sort(tm.edges, axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    open_edges, non_manifold = int((uses == 1).sum()), int((uses > 2).sum())
    problems = [f"{open_edges} open (boundary) edges"] if open_edges else []
    problems += [f"{non_manifold} non-manifold edges"] if non_manifold else []
    try:
        with np.errstate(invalid="ignore", divide="ignore"):  # trimesh's centre of mass of a flat mesh
            proxy = collision_proxy(vertices, faces, name)
    except CollisionMeshError as exc:
        raise MeshInputError(
            f"{path}: the mesh encloses no volume (a flat sheet{': ' + ', '.join(problems) if problems else ''}; "
            "not even its convex hull is a solid), so poses cannot be collision-checked: import a closed mesh"
        ) from exc
    problems = problems or ["inconsistently wound or inside-out faces"]
    collisions = {
        "mesh": "the mesh itself",
        "repaired": "a trimesh-repaired copy (close the mesh, e.g. MeshLab 'Close Holes', to control the repair)",
        "convex_hull": "its convex hull, which rejects some near placements (close the mesh, e.g. MeshLab "
        "'Close Holes' / 'Repair non Manifold Edges', for tighter ones)",
    }
    log.warning(
        "%s: mesh is not watertight (%s remain after cleaning); imported anyway: silhouettes are drawn "
        "without back-face culling and exact collisions use %s",
        path,
        ", ".join(problems),
        collisions[proxy.kind],
    )


def known_classes(folder: Path) -> dict[str, tuple[int | None, Path]]:
    """name -> (class_id, file) for every *.yaml in `folder`; tolerant of broken files."""
    import yaml

    found: dict[str, tuple[int | None, Path]] = {}
    if not folder.is_dir():
        return found
    for meta_path in sorted(folder.glob("*.yaml")):
        try:
            meta = yaml.safe_load(meta_path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            log.warning("%s: unreadable (%s); counting its file name as a taken class name", meta_path, exc)
            meta = None
        meta = meta if isinstance(meta, dict) else {}
        name = meta.get("name") if isinstance(meta.get("name"), str) else meta_path.stem
        cid = meta.get("class_id")
        found[name] = (cid if isinstance(cid, int) and not isinstance(cid, bool) else None, meta_path)
        found.setdefault(meta_path.stem, found[name])
    return found


def _check_args(name: str, decimate: int | None, class_id: int | None, points: int) -> None:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(
            f"--name {name!r}: a class name must be lower-case letters, digits and '_' only (e.g. 'my_mug')"
        )
    if decimate is not None and (isinstance(decimate, bool) or not isinstance(decimate, int) or decimate < 4):
        raise ValueError(f"--decimate {decimate!r}: expected a face count >= 4, or none")
    if class_id is not None and (isinstance(class_id, bool) or not isinstance(class_id, int) or class_id < 1):
        raise ValueError(f"--class-id {class_id!r}: expected a positive integer, or none for the next free id >= 1000")
    if isinstance(points, bool) or not isinstance(points, int) or points < 1:
        raise ValueError(f"--points {points!r}: expected a positive number of model points")


def _choose_class_id(class_id: int | None, taken: list[tuple[int | None, Path]]) -> int:
    """`class_id` if free, else (when None) the smallest unused id >= 1000."""
    used = {cid: p for cid, p in taken if cid is not None}
    if class_id is None:
        cid = _FIRST_USER_CLASS_ID
        while cid in used:
            cid += 1
        return cid
    if class_id in used:
        free = _FIRST_USER_CLASS_ID
        while free in used:
            free += 1
        raise ValueError(
            f"--class-id {class_id}: already used by {used[class_id]} (pick another, e.g. {free}, or leave it out)"
        )
    return class_id


# ------------------------------------------------------------------------------ import


def import_mesh(
    path: Path | str,
    name: str,
    units: str = "m",
    into: Path | str = "assets_user",
    decimate: int | None = None,
    class_id: int | None = None,
    points: int = 10_000,
    clean: bool = True,
    symmetry: dict[str, list] | None = None,
    recentre: bool = True,
    builtin_ids_taken: bool = True,
    source_note: str | None = None,
) -> Path:
    """Import a mesh file as a new object class: INTO/NAME.yaml + INTO/NAME/.

    Pipeline: read (to metres, module doc) -> clean (optional) -> decimate to about
    `decimate` faces (optional) -> recentre on the bounding-box centre -> tabletop size
    check -> measure diameter and bbox -> write NAME/mesh.ply (+ texture.png),
    NAME/model_points_{points}.npy (Poisson-disk) and NAME.yaml. Everything is written
    in a temporary folder inside INTO and renamed into place, so a failed import leaves
    INTO as it was.

    Bad inputs: every problem with the file is a MeshInputError naming the file, what is
    wrong and the fix (missing file, unsupported suffix, content of another format,
    no faces, NaN/inf vertices, zero-area faces only, a size outside
    TABLETOP_DIAMETER_RANGE, which names the --units that fits). Repairs log a warning:
    small holes closed, duplicate and zero-area faces dropped (clean=True). A mesh left
    open or non-manifold is imported with a warning when the pipeline can use it, and
    refused when no solid collision stand-in exists (`_check_closed` says why). A
    missing or unreadable texture (PLY TextureFile, OBJ map_Kd, also a missing MTL)
    imports without the texture, with a warning naming the image: the geometry, which
    annotations and collisions depend on, is intact, and the class can be imported
    again once the image is restored.

    Args:
        path: the mesh file (SUPPORTED_SUFFIXES).
        name: class name, lower-case letters, digits and '_'; not already in INTO or
            among the built-in classes.
        units: unit of the file's coordinates (m, cm, mm); a USD stage's metersPerUnit wins.
        into: folder of user metadata files (created if missing).
        decimate: target face count, or None to keep the mesh as it is.
        class_id: integer id, or None for the smallest unused id >= 1000 (INTO and built-ins).
        points: number of model points to sample and cache.
        clean: remove duplicate/degenerate elements and close small holes (pymeshlab).
        symmetry: {"discrete": [[16 floats, translation in metres]], "continuous":
            [{"axis": [3], "offset": [3] metres}]} in the model frame of the file (after
            the unit scale); None for an asymmetric class. Must be given with
            recentre=False (a recentred mesh would move the symmetries' origin).
        recentre: move the origin to the bounding-box centre; False keeps the file's
            model frame (BOP models, whose poses refer to that frame).
        builtin_ids_taken: an explicit `class_id` must differ from the built-ins' ids too;
            False checks it against INTO only (ids need be unique only within a scene,
            which scene validation checks).
        source_note: the metadata's `source` text; default "imported from FILE".

    Returns:
        Path of the metadata file INTO/NAME.yaml.

    Raises:
        MeshFileNotFoundError: `path` does not exist (a FileNotFoundError).
        MeshInputError: the file cannot become an asset (see "Bad inputs"; a ValueError).
        ValueError: bad name, taken name or id, unknown units.
    """
    _check_args(name, decimate, class_id, points)
    path = _check_source(Path(path))
    _unit_scale(units, path)
    into = Path(into)
    taken = known_classes(into)
    builtin = builtin_meta_dir()
    builtins = known_classes(builtin) if builtin.resolve() != into.resolve() else {}
    if name in taken or (into / name).exists():
        where = taken[name][1] if name in taken else into / name
        raise ValueError(f"--name {name!r}: class already exists in {where} (choose another name or delete it)")
    if name in builtins:
        raise ValueError(f"--name {name!r}: a built-in class has this name ({builtins[name][1]}); choose another name")
    if symmetry is not None and recentre:
        raise ValueError(f"{path}: symmetries were given with recentre=True (expected recentre=False)")
    id_scope = [*builtins.values(), *taken.values()] if builtin_ids_taken or class_id is None else [*taken.values()]
    cid = _choose_class_id(class_id, id_scope)

    mesh, source = _read(path, units)
    _check_surface(mesh, path)
    _check_tabletop(mesh_diameter(mesh.vertices), path, source)  # fail fast, before cleaning
    if clean:
        mesh = _clean(mesh, path)
    if decimate is not None:
        mesh = _decimate(mesh, decimate, path)
    if recentre:
        centre = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2.0
        mesh = mesh.transformed(offset=-centre)
    diameter = mesh_diameter(mesh.vertices)
    _check_tabletop(diameter, path, source)
    bbox_min, bbox_size = bounding_box(mesh.vertices)
    _check_surface(mesh, path)  # decimation can flatten a mesh too
    _check_closed(mesh, path, name)
    model_points = sample_model_points(mesh, points)

    if source_note is None:
        source_note = f"imported from {path.name}"
    if source.stage_mpu is not None and source.stage_mpu != UNITS_TO_METRES[source.label]:
        source_note += f" (stage metersPerUnit {source.stage_mpu:g})"
    fields = {
        "name": name,
        "display_name": name.replace("_", " "),
        "class_id": cid,
        "mesh": f"{name}/mesh.ply",
        "units": source.label,
        "diameter": float(diameter),
        "bbox": {"min": [float(x) for x in bbox_min], "size": [float(x) for x in bbox_size]},
        "symmetry": symmetry or {"discrete": [], "continuous": []},
        "mirror_symmetric": False,
        "source": source_note,
        "licence": "as the source file (user-provided)",
    }
    return _write_atomically(into, name, mesh, model_points, fields)


def _write_atomically(into: Path, name: str, mesh: AssetMesh, model_points: np.ndarray, fields: dict[str, Any]) -> Path:
    """Build NAME/ and NAME.yaml in a temp folder inside INTO, then rename them in.

    The temp folder is named by synthgen.core.files.temp_path (unique per process and
    call); the files in it are written and fsynced by core.files before the renames, and
    INTO is fsynced after each rename.
    """
    from synthgen.assets.mesh import save_asset_mesh

    created_into = not into.exists()
    into.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(into / name)
    tmp.mkdir()
    folder, meta = into / name, into / f"{name}.yaml"
    moved = False
    try:
        save_asset_mesh(tmp / name, mesh)
        with atomic_open(tmp / name / f"model_points_{len(model_points)}.npy", "wb") as fh:
            np.save(fh, model_points)
        write_metadata(tmp / f"{name}.yaml", fields)
        os.rename(tmp / name, folder)  # fails rather than merging if NAME/ appeared meanwhile
        moved = True
        fsync_dir(into)
        if meta.exists():
            raise FileExistsError(f"{meta}: appeared during the import (another import of {name!r}?)")
        os.replace(tmp / f"{name}.yaml", meta)
        fsync_dir(into)
    except BaseException:
        if moved:
            shutil.rmtree(folder, ignore_errors=True)
        shutil.rmtree(tmp, ignore_errors=True)
        if created_into:
            try:
                into.rmdir()  # only if still empty: never remove what others put there
            except OSError:
                pass
        raise
    shutil.rmtree(tmp, ignore_errors=True)
    log.info("%s -> class %r (id %d): %s", fields["source"], name, fields["class_id"], meta)
    return meta
