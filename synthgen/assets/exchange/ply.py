"""PLY files -> Parts: vertex or face colours, or UVs with the header's TextureFile."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from synthgen.assets.exchange.parts import Part, first_line, read_texture
from synthgen.assets.mesh import MeshInputError

__all__ = ["read_ply_parts"]

log = logging.getLogger(__name__)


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


def read_ply_parts(path: Path) -> list[Part]:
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
            texture = read_texture(tex_path, path)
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
            part = Part(np.asarray(geom.vertices, dtype=np.float64), np.asarray(geom.faces, dtype=np.int64))
            if texture is not None and uv is not None:
                part.uv, part.texture = uv, texture
            return [part]
        with open(path, "rb") as fh:
            kw = load_ply(fh, resolver=None, fix_texture=False, skip_materials=True)
    except Exception as exc:  # trimesh raises many kinds for a malformed file
        raise MeshInputError(
            f"{path}: could not read it as PLY ({type(exc).__name__}: {first_line(exc)}); "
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
    part = Part(vertices, faces)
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
