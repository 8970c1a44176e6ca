"""Repair an imported mesh without losing colour: clean it, close small holes, decimate it.

Cleaning never loses colour: vertices are merged only where position, UV and colour all
agree (so UV and colour seams stay split), pymeshlab removes duplicate and zero-area
faces and unreferenced vertices, and holes of up to 30 edges are closed on the welded
geometry with patch faces that reuse existing vertices (a patch takes its rim's UVs or
colours). Decimation (synthgen.assets.meshlab.decimate, the parameters the built-in
animals use) welds colour seams (one side's colour wins); textured meshes keep their UV
seams through pymeshlab's texture-aware quadric collapse. Every repair logs a warning
naming the file and what changed.

synthgen.assets.meshlab stays the one place that loads pymeshlab and holds the shared
decimation parameters; the built-in animals' cache key hashes that file, so this
importer-only code lives here.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.assets.exchange.parts import first_line, split_corners
from synthgen.assets.mesh import AssetMesh, MeshInputError

__all__ = ["clean_mesh", "close_small_holes", "decimate_mesh", "merge_duplicate_vertices"]

log = logging.getLogger(__name__)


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
        first, inverse = split_corners(faces.reshape(-1), [wedge])
        corner_vertex = faces.reshape(-1)[first]
        vertices, uv, faces = vertices[corner_vertex], wedge[first], inverse.reshape(-1, 3)
        colors = None if colors is None else colors[corner_vertex]
    elif like.uv is not None:
        uv = np.asarray(cm.vertex_tex_coord_matrix(), dtype=np.float64)
    return AssetMesh(vertices, faces, uv=uv, vertex_colors=colors, texture=like.texture)


def merge_duplicate_vertices(mesh: AssetMesh) -> AssetMesh:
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


def close_small_holes(mesh: AssetMesh, path: Path, max_hole_edges: int = 30) -> AssetMesh:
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
        log.warning("%s: small holes not closed (%s)", path, first_line(exc))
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


def clean_mesh(mesh: AssetMesh, path: Path) -> AssetMesh:
    """Remove duplicate vertices/faces, zero-area faces, unreferenced vertices; close holes.

    pymeshlab's own duplicate-vertex merge would weld UV and colour seams, so vertices are
    merged here only where position and attributes all agree; the face and vertex
    removals run in pymeshlab, which carries vertex colours and tex coords through them.
    """
    mesh = merge_duplicate_vertices(mesh)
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
    return close_small_holes(mesh, path)


def decimate_mesh(mesh: AssetMesh, target_faces: int, path: Path) -> AssetMesh:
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
