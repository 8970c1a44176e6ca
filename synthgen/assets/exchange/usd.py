"""USD, USDA, USDC and USDZ stages -> Parts (through pxr, imported when a stage is read).

Every visible UsdGeom.Mesh that is not a guide (proxies only when there is nothing else),
instance proxies included, at the default time (else the first sample); polygons
fan-triangulated, holeIndices dropped, leftHanded orientation and mirroring transforms
re-wound to counter-clockwise; subdivision surfaces are taken as their cage. Colour: a
bound UsdPreviewSurface's diffuseColor texture (UsdUVTexture, through UsdPrimvarReader /
UsdTransform2d, also packed in a USDZ), else its authored constant diffuseColor, else
the displayColor primvar; materialBind GeomSubsets are honoured. Vertices stay in stage
units; the stage's authored metersPerUnit is returned beside them (synthgen.assets.
exchange.load applies it). The upAxis is not applied: the file's own axes become the
model frame, as for every other format.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.assets.exchange.parts import Part, first_line, image_rgb, split_corners
from synthgen.assets.mesh import MeshInputError
from synthgen.core.colour import linear_to_srgb_u8

__all__ = ["read_usd_parts"]

log = logging.getLogger(__name__)


def _source_attr(inp: Any) -> Any:
    """The attribute that produces a UsdShade input's value (a shader output or a value)."""
    attrs = inp.GetValueProducingAttributes()
    return attrs[0] if attrs else None


def _connected_shader(inp: Any) -> Any:
    """The shader whose output drives `inp`, or None when `inp` is a plain value."""
    from pxr import UsdShade

    attr = _source_attr(inp) if inp else None
    if attr is None or not UsdShade.Output.IsOutput(attr):
        return None
    return UsdShade.Shader(attr.GetPrim())


def _shader_id(shader: Any) -> str:
    value = shader.GetIdAttr().Get() if shader else None
    return str(value) if value else ""


def _read_texture(file_value: Any, path: Path) -> np.ndarray | None:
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
    return image_rgb(Image.open(io.BytesIO(bytes(asset.GetBuffer()))))


def _material_colour(material: Any, path: Path) -> dict[str, Any]:
    """What a bound UsdPreviewSurface says about colour.

    Returns:
        {} (nothing usable), {"constant": (3,) linear}, or {"texture": (H, W, 3) uint8,
        "varname": st primvar name, "transform": (scale, rotation_deg, translation) or None}.
    """
    if not material:
        return {}
    shader = material.ComputeSurfaceSource()[0]
    if _shader_id(shader) != "UsdPreviewSurface":
        return {}
    diffuse = shader.GetInput("diffuseColor")
    if not diffuse:
        return {}
    texture_shader = _connected_shader(diffuse)
    if texture_shader is None:
        attr = _source_attr(diffuse)
        if attr is None or not attr.HasAuthoredValue():
            return {}  # UsdPreviewSurface's fallback grey says nothing; displayColor may
        return {"constant": np.asarray(attr.Get(), dtype=np.float64)[:3]}
    if _shader_id(texture_shader) != "UsdUVTexture":
        return {}
    file_input = texture_shader.GetInput("file")
    file_attr = _source_attr(file_input) if file_input else None  # may come from a material input
    texture = _read_texture(file_attr.Get() if file_attr is not None else None, path)
    if texture is None:
        return {}
    varname, transform = "st", None
    reader = _connected_shader(texture_shader.GetInput("st"))
    if reader is not None and _shader_id(reader) == "UsdTransform2d":

        def value(name: str, default: Any) -> Any:
            inp = reader.GetInput(name)
            attr = _source_attr(inp) if inp else None
            got = attr.Get() if attr is not None else None
            return default if got is None else got

        transform = (
            np.asarray(value("scale", (1.0, 1.0)), dtype=np.float64),
            float(value("rotation", 0.0)),
            np.asarray(value("translation", (0.0, 0.0)), dtype=np.float64),
        )
        reader = _connected_shader(reader.GetInput("in"))
    if reader is not None and _shader_id(reader).startswith("UsdPrimvarReader"):
        inp = reader.GetInput("varname")
        attr = _source_attr(inp) if inp else None
        if attr is not None and attr.Get():
            varname = str(attr.Get())
    return {"texture": texture, "varname": varname, "transform": transform}


def _corner_values(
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


def _mesh_parts(prim: Any, xform_cache: Any, time: Any, path: Path) -> list[Part]:
    """One UsdGeom.Mesh -> parts (one per bound material), world frame, stage units."""
    from pxr import UsdGeom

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
    n_faces = len(counts)
    tri_face, tri_corners = _fan_triangles(counts, mesh.GetHoleIndicesAttr().Get(time))
    flip = (mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded) != (np.linalg.det(matrix[:3, :3]) < 0)
    if flip:
        tri_corners = tri_corners[:, ::-1]
    corner_face = np.repeat(np.arange(n_faces), counts)
    primvars = UsdGeom.PrimvarsAPI(prim)

    def corners(name: str) -> np.ndarray | None:
        return _corner_values(primvars.GetPrimvar(name), time, len(points), indices, corner_face, n_faces)

    display = corners("displayColor")
    texcoord_names = [
        pv.GetPrimvarName() for pv in primvars.GetPrimvars() if pv.GetTypeName().role == "TextureCoordinate"
    ]
    materials, face_group = _face_materials(prim, time, n_faces)
    parts = []
    for gi, material in enumerate(materials):
        tris = tri_corners[face_group[tri_face] == gi]
        if not len(tris):
            continue
        used = tris.reshape(-1)
        colour = _material_colour(material, path)
        uv_c, col_c, texture = _corner_colours(colour, corners, texcoord_names, display, len(indices), where)
        attrs = [a[used] for a in (uv_c, col_c) if a is not None]
        first, inverse = split_corners(indices[used], attrs)
        part = Part(world[indices[used][first]], inverse.reshape(-1, 3))
        if texture is not None:
            part.uv, part.texture = np.asarray(uv_c[used][first], dtype=np.float64), texture
        elif col_c is not None:
            part.colors = linear_to_srgb_u8(col_c[used][first])
        parts.append(part)
    return parts


def _fan_triangles(counts: np.ndarray, holes: Any) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate every polygon but the holes, keeping corner ids so corner primvars follow.

    Args:
        counts: (f,) int64 faceVertexCounts.
        holes: the mesh's holeIndices (face ids to drop), or None.

    Returns:
        tri_face: (t,) the polygon of each triangle; tri_corners: (t, 3) the corner ids
        (indices into faceVertexIndices) of each triangle, in the polygon's order.
    """
    n_faces = len(counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    keep = counts >= 3
    if holes is not None and len(holes):
        keep[np.asarray(holes, dtype=np.int64)[np.asarray(holes) < n_faces]] = False
    n_tri = np.where(keep, counts - 2, 0)
    tri_face = np.repeat(np.arange(n_faces), n_tri)
    fan = np.arange(len(tri_face)) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    c0 = starts[tri_face]
    return tri_face, np.stack([c0, c0 + fan + 1, c0 + fan + 2], axis=1)


def _face_materials(prim: Any, time: Any, n_faces: int) -> tuple[list[Any], np.ndarray]:
    """Material per face: the prim's binding, overridden by materialBind GeomSubsets.

    Returns:
        The bound materials (the prim's first, maybe an invalid UsdShade.Material), and
        (n_faces,) int64 the index into them of each face.
    """
    from pxr import UsdShade

    binding = UsdShade.MaterialBindingAPI(prim)
    materials = [binding.ComputeBoundMaterial()[0]]
    face_group = np.zeros(n_faces, dtype=np.int64)
    for subset in binding.GetMaterialBindSubsets():
        face_ids = np.asarray(subset.GetIndicesAttr().Get(time) or [], dtype=np.int64)
        face_group[face_ids[(face_ids >= 0) & (face_ids < n_faces)]] = len(materials)
        materials.append(UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()[0])
    return materials, face_group


def _corner_colours(
    colour: dict[str, Any],
    corners: Callable[[str], np.ndarray | None],
    texcoord_names: list[str],
    display: np.ndarray | None,
    n_corners: int,
    where: str,
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """A material's colour (_material_colour) as per-corner values of one mesh.

    Args:
        colour: what the bound material says (_material_colour).
        corners: a primvar name -> its (n_corners, d) values, or None.
        texcoord_names: the mesh's texture-coordinate primvars, first choice first.
        display: the displayColor primvar per corner, or None.
        n_corners: the mesh's corner count (len(faceVertexIndices)).
        where: "FILE: PRIM", for warnings.

    Returns:
        uv: (n_corners, 2) or None; colours: (n_corners, 3) linear or None; texture:
        (H, W, 3) uint8 when `uv` samples it, else None.
    """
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
            col_c = np.broadcast_to(colour["constant"], (n_corners, 3))
        elif display is not None and display.shape[1] >= 3:
            col_c = display[:, :3]
    return uv_c, col_c, texture


def read_usd_parts(path: Path) -> tuple[list[Part], float | None]:
    """USD/USDA/USDC/USDZ: every visible, non-guide UsdGeom.Mesh, world transforms applied.

    Returns:
        parts in stage units, and the stage's authored metersPerUnit (None if unauthored).
    """
    from pxr import Tf, Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        raise MeshInputError(
            f"{path}: could not open it as a USD stage ({first_line(exc)}); the file is damaged or of another format"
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
        parts += _mesh_parts(prim, xform_cache, time, path)
    return parts, mpu
