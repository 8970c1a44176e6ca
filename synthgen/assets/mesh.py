"""The in-memory asset mesh and its on-disk form (binary PLY + optional texture PNG).

One mesh type serves every class, built-in or imported, so both renderers and all
geometry code read the same thing. Units are metres; the mesh is centred on its
bounding-box centre (docs/architecture.md, "Assets"). Files are written atomically
(synthgen.core.files).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from synthgen.core.files import atomic_open, write_bytes_atomic

__all__ = [
    "AssetMesh",
    "MeshFileNotFoundError",
    "MeshInputError",
    "load_asset_mesh",
    "read_ply",
    "save_asset_mesh",
    "write_ply",
]


class MeshInputError(ValueError):
    """A mesh file (or a texture it names) that cannot become an asset as it is.

    The message names the file, what is wrong and the fix. A ValueError, so the CLI
    reports it as a one-line error with exit status 2.
    """


class MeshFileNotFoundError(MeshInputError, FileNotFoundError):
    """A mesh file, or a file it names (MTL, texture), does not exist."""


@dataclass(frozen=True, eq=False)
class AssetMesh:
    """A triangle mesh with colour, in metres.

    Attributes:
        vertices: (n, 3) float64, metres, model frame.
        faces: (m, 3) int64 vertex indices, counter-clockwise seen from outside.
        uv: optional (n, 2) float64 texture coordinates, origin bottom-left (OpenGL/PLY).
            Vertices may be duplicated along UV seams; `welded()` merges them.
        vertex_colors: optional (n, 3) uint8 sRGB.
        texture: optional (H, W, 3) uint8 sRGB image sampled by `uv`.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    texture: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must be (n, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must be (m, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"faces index outside 0..{len(v) - 1}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        if self.uv is not None:
            uv = np.asarray(self.uv, dtype=np.float64)
            if uv.shape != (len(v), 2):
                raise ValueError(f"uv must be ({len(v)}, 2), got {uv.shape}")
            object.__setattr__(self, "uv", uv)
        if self.vertex_colors is not None:
            c = np.asarray(self.vertex_colors)
            if c.shape != (len(v), 3):
                raise ValueError(f"vertex_colors must be ({len(v)}, 3), got {c.shape}")
            object.__setattr__(self, "vertex_colors", c.astype(np.uint8))
        if self.texture is not None:
            t = np.asarray(self.texture)
            if t.ndim != 3 or t.shape[2] != 3:
                raise ValueError(f"texture must be (H, W, 3), got {t.shape}")
            object.__setattr__(self, "texture", t.astype(np.uint8))

    def welded(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices and faces with duplicate positions (UV seams) merged.

        Returns:
            (k, 3) float64 vertices and (m, 3) int64 faces: the geometry alone, which is
            what watertightness, collision and silhouettes are defined on.
        """
        key = np.round(self.vertices / 1e-9).astype(np.int64)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        return self.vertices[first], inverse.reshape(-1)[self.faces]

    def transformed(self, scale: float = 1.0, offset: np.ndarray | None = None) -> AssetMesh:
        """A copy with vertices scaled, then shifted by `offset` (metres)."""
        v = self.vertices * scale
        if offset is not None:
            v = v + np.asarray(offset, dtype=np.float64)
        return replace(self, vertices=v)

    def vertex_rgb(self) -> np.ndarray:
        """(n, 3) uint8 colour per vertex: vertex colours, else the texture at each UV."""
        if self.vertex_colors is not None:
            return self.vertex_colors
        if self.texture is not None and self.uv is not None:
            return sample_texture(self.texture, self.uv)
        return np.full((len(self.vertices), 3), 180, dtype=np.uint8)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest-texel lookup; uv (k, 2) with origin bottom-left. Returns (k, 3) uint8."""
    h, w = texture.shape[:2]
    col = np.clip(np.floor(uv[:, 0] * w), 0, w - 1).astype(np.int64)
    row = np.clip(np.floor((1.0 - uv[:, 1]) * h), 0, h - 1).astype(np.int64)
    return texture[row, col]


_PLY_DTYPES = {
    "char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4",
    "uint": "<u4", "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1",
    "int16": "<i2", "uint16": "<u2", "int32": "<i4", "uint32": "<u4",
    "float32": "<f4", "float64": "<f8",
}  # fmt: skip


def ply_bytes(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    uv_names: tuple[str, str] = ("s", "t"),
    comment: str = "synthgen asset, metres",
    texture_name: str | None = None,
) -> bytes:
    """A binary little-endian triangle PLY: x y z (float32), then the UVs (float32) under
    `uv_names` when given, then red green blue (uchar) when given. `texture_name` becomes a
    `comment TextureFile` line, the convention Blender's and MeshLab's readers follow."""
    n, m = len(vertices), len(faces)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if uv is not None:
        fields += [(uv_names[0], "<f4"), (uv_names[1], "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(n, dtype=fields)
    vert["x"], vert["y"], vert["z"] = np.asarray(vertices, dtype=np.float64).T
    if uv is not None:
        vert[uv_names[0]], vert[uv_names[1]] = np.asarray(uv).T
    if colors is not None:
        vert["red"], vert["green"], vert["blue"] = np.asarray(colors, dtype=np.uint8).T
    face = np.empty(m, dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = faces
    ply_type = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"comment {comment}"]
    if texture_name:
        header.append(f"comment TextureFile {texture_name}")
    header.append(f"element vertex {n}")
    header += [f"property {ply_type[t]} {name}" for name, t in fields]
    header += [f"element face {m}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def write_ply(path: str | Path, mesh: AssetMesh, texture_name: str | None = None) -> None:
    """Write the mesh as a PLY that Blender, Mitsuba and trimesh all read (atomically).

    Vertex properties: x y z (metres), s t when the mesh has UVs (the names Blender's
    importer reads), red green blue when it has vertex colours.
    """
    data = ply_bytes(mesh.vertices, mesh.faces, mesh.uv, mesh.vertex_colors, texture_name=texture_name)
    write_bytes_atomic(path, data)


def read_ply(path: str | Path) -> AssetMesh:
    """Read a PLY written by `write_ply` (or any binary-LE / ASCII triangle PLY).

    Raises:
        MeshFileNotFoundError: the file does not exist.
        MeshInputError: naming the file when the header, the data or the faces are not
            understood (not a PLY, truncated, polygons, non-finite vertices).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise MeshFileNotFoundError(f"{path}: mesh file not found (check the path)") from exc
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshInputError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    try:
        mesh = _parse_ply(path, data, end)
    except MeshInputError:
        raise
    except (ValueError, KeyError, IndexError) as exc:  # numpy's "buffer is smaller than requested size" and kin
        raise MeshInputError(
            f"{path}: PLY data does not match its header ({type(exc).__name__}: {exc}); "
            "the file is truncated or damaged: export it again"
        ) from exc
    if not np.isfinite(mesh.vertices).all():
        bad = np.flatnonzero(~np.isfinite(mesh.vertices).all(axis=1))
        raise MeshInputError(
            f"{path}: {len(bad)} vertices with NaN or inf coordinates (first: vertex {bad[0]}); export it again"
        )
    return mesh


def _parse_ply(path: Path, data: bytes, end: int) -> AssetMesh:
    """read_ply's body: parse the header and elements of `data`."""
    body_start = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements = None, []
    for line in lines:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property":
            elements[-1][2].append(tok[1:])
    if fmt not in ("binary_little_endian", "ascii"):
        raise MeshInputError(f"{path}: PLY format {fmt!r} not supported (expected binary_little_endian or ascii)")
    arrays: dict[str, np.ndarray] = {}
    faces = None
    if fmt == "ascii":
        rows = data[body_start:].decode("ascii").split("\n")
        pos = 0
        for name, count, props in elements:
            chunk = rows[pos : pos + count]
            pos += count
            if name == "vertex":
                table = np.array([r.split() for r in chunk], dtype=np.float64)
                for i, p in enumerate(props):
                    arrays[p[-1]] = table[:, i]
            elif name == "face":
                faces = np.array([r.split()[1:4] for r in chunk], dtype=np.int64)
    else:
        offset = body_start
        for name, count, props in elements:
            if props and props[0][0] == "list":
                count_t, index_t = _PLY_DTYPES[props[0][1]], _PLY_DTYPES[props[0][2]]
                dt = np.dtype([("n", count_t), ("idx", index_t, (3,))])
                rec = np.frombuffer(data, dtype=dt, count=count, offset=offset)
                if count and not np.all(rec["n"] == 3):
                    raise MeshInputError(f"{path}: faces must be triangles (found polygons)")
                faces = rec["idx"].astype(np.int64)
            else:
                dt = np.dtype([(p[1], _PLY_DTYPES[p[0]]) for p in props])
                rec = np.frombuffer(data, dtype=dt, count=count, offset=offset)
                if name == "vertex":
                    arrays = {k: rec[k].astype(np.float64) for k in rec.dtype.names}
            offset += dt.itemsize * count
    if faces is None or "x" not in arrays:
        raise MeshInputError(f"{path}: PLY has no vertex positions or no faces")
    vertices = np.stack([arrays["x"], arrays["y"], arrays["z"]], axis=1)
    uv = None
    for un, vn in (("u", "v"), ("s", "t"), ("texture_u", "texture_v")):
        if un in arrays and vn in arrays:
            uv = np.stack([arrays[un], arrays[vn]], axis=1)
            break
    colors = None
    if all(c in arrays for c in ("red", "green", "blue")):
        colors = np.stack([arrays["red"], arrays["green"], arrays["blue"]], axis=1).astype(np.uint8)
    return AssetMesh(vertices, faces, uv=uv, vertex_colors=colors)


def save_asset_mesh(folder: str | Path, mesh: AssetMesh) -> Path:
    """Write `mesh.ply` (and `texture.png` when textured) into `folder`; return the PLY path.

    The texture is written first, so a mesh.ply that exists has its texture beside it.
    """
    from PIL import Image

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    texture_name = None
    if mesh.texture is not None:
        texture_name = "texture.png"
        with atomic_open(folder / texture_name, "wb") as fh:
            Image.fromarray(mesh.texture).save(fh, format="PNG")
    ply = folder / "mesh.ply"
    write_ply(ply, mesh, texture_name)
    return ply


def load_asset_mesh(ply_path: str | Path) -> AssetMesh:
    """Read a mesh PLY and, when it names one, its texture PNG beside it.

    Raises:
        MeshFileNotFoundError: the PLY or the texture it names is missing.
        MeshInputError: the PLY is not readable (read_ply), or the texture is not an image.
    """
    from PIL import Image, UnidentifiedImageError

    ply_path = Path(ply_path)
    mesh = read_ply(ply_path)
    header = ply_path.read_bytes()[:4096].decode("ascii", "replace")
    for line in header.splitlines():
        if line.startswith("comment TextureFile "):
            tex_path = ply_path.parent / line.split(" ", 2)[2].strip()
            if not tex_path.exists():
                raise MeshFileNotFoundError(
                    f"{ply_path}: texture {tex_path} named in the PLY is missing (restore it, or re-import the class)"
                )
            try:
                with Image.open(tex_path) as image:
                    tex = np.asarray(image.convert("RGB"))
            except (OSError, UnidentifiedImageError, ValueError) as exc:  # PIL: truncated or not an image
                raise MeshInputError(
                    f"{ply_path}: texture {tex_path} is not a readable image ({exc}); "
                    "restore it, or re-import the class"
                ) from exc
            return replace(mesh, texture=tex)
    return mesh
