"""The built-in wooden die: a 16 mm cube with rounded edges, pips in a wood texture.

Faces (outward normal -> value): +z 1, +x 2, +y 3, -y 4, -x 5, -z 6, so opposite faces
sum to 7 and 1, 2, 3 run counter-clockwise around their shared corner (the usual
Western die). Each face's pips are painted into its own cell of a 3x2 texture atlas;
the wood grain is a function of the texel's 3D position, so it runs on across edges
as in a real block of wood.
"""

from __future__ import annotations

import numpy as np

from synthgen.assets.mesh import AssetMesh

__all__ = ["BUILDER_VERSION", "DIE_SIZE", "FACE_VALUES", "PIP_LAYOUT", "build_die"]

BUILDER_VERSION = 1
DIE_SIZE = 0.016  # metres, edge length
EDGE_RADIUS = 0.0016  # metres, rounding of edges and corners
PIP_RADIUS = 0.0014  # metres
CELL_PX = 256  # texture atlas cell size (16 texels per mm)

# (outward normal, value). Opposite normals carry values summing to 7.
FACE_VALUES: tuple[tuple[tuple[int, int, int], int], ...] = (
    ((0, 0, 1), 1), ((1, 0, 0), 2), ((0, 1, 0), 3),
    ((0, -1, 0), 4), ((-1, 0, 0), 5), ((0, 0, -1), 6),
)  # fmt: skip

# Pip centres in face-local units (right, up), multiples of the pip-grid spacing.
PIP_LAYOUT: dict[int, tuple[tuple[int, int], ...]] = {
    1: ((0, 0),),
    2: ((1, 1), (-1, -1)),
    3: ((1, 1), (0, 0), (-1, -1)),
    4: ((1, 1), (-1, 1), (1, -1), (-1, -1)),
    5: ((1, 1), (-1, 1), (0, 0), (1, -1), (-1, -1)),
    6: ((1, 1), (-1, 1), (1, 0), (-1, 0), (1, -1), (-1, -1)),
}
PIP_SPACING = 0.0045  # metres between pip-grid positions


def _face_frame(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(right, up) unit vectors of a face seen from outside, so textures are not mirrored."""
    up = np.array([0.0, 1.0, 0.0]) if abs(normal[2]) == 1 else np.array([0.0, 0.0, 1.0])
    return np.cross(up, normal), up


def _grid_coordinates(half: float, radius: float) -> np.ndarray:
    """Face-grid coordinates in [-half, half], denser over the rounded rims."""
    rim = np.linspace(-half, -half + radius, 7)
    middle = np.linspace(-half + radius, half - radius, 13)
    return np.concatenate([rim, middle[1:-1], -rim[::-1]])


def _wood(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(k, 3) uint8 wood colour at 3D points (metres): growth rings along the block's x."""
    freqs = rng.normal(0.0, 180.0, (6, 3))
    phases = rng.uniform(0, 2 * np.pi, 6)
    warp = sum(np.sin(points @ f + p) for f, p in zip(freqs, phases, strict=True)) * 0.0006
    centre = np.array([0.0, -0.03, 0.011])  # the tree's pith, outside the die
    radius = np.linalg.norm((points - centre)[:, 1:], axis=1) + warp
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * radius / 0.0011)
    streak = 0.5 + 0.5 * np.sin(points[:, 0] * 9000.0 + 40.0 * warp / 0.0006)
    light = np.array([222.0, 186.0, 136.0])
    dark = np.array([176.0, 128.0, 80.0])
    mix = np.clip(0.65 * rings**3 + 0.15 * streak, 0, 1)[:, None]
    return np.clip(light * (1 - mix) + dark * mix, 0, 255).astype(np.uint8)


def _face_texture(normal: np.ndarray, value: int, half: float, rng: np.random.Generator) -> np.ndarray:
    """(CELL_PX, CELL_PX, 3) uint8: wood plus the value's pips, row 0 at the top (up)."""
    right, up = _face_frame(normal)
    centres = (np.arange(CELL_PX) + 0.5) / CELL_PX * 2 * half - half
    a, b = np.meshgrid(centres, -centres)  # row 0 = top = +up
    points = a.reshape(-1, 1) * right + b.reshape(-1, 1) * up + half * normal
    color = _wood(points, rng).astype(np.float64).reshape(CELL_PX, CELL_PX, 3)
    texel = 2 * half / CELL_PX
    ink = np.array([34.0, 24.0, 18.0])
    for i, j in PIP_LAYOUT[value]:
        dist = np.hypot(a - i * PIP_SPACING, b - j * PIP_SPACING)
        cover = np.clip((PIP_RADIUS - dist) / texel + 0.5, 0, 1)[..., None]
        color = color * (1 - cover) + ink * cover
    return np.clip(color, 0, 255).astype(np.uint8)


def build_die(size: float = DIE_SIZE, edge_radius: float = EDGE_RADIUS) -> AssetMesh:
    """Build the die mesh (metres, centred) with its UV-mapped pip texture.

    Returns:
        AssetMesh with vertices duplicated along the six face seams (UVs differ there);
        `welded()` gives the closed geometry.
    """
    half = size / 2
    rng = np.random.default_rng(20240516)
    grid = _grid_coordinates(half, edge_radius)
    n = len(grid)
    ga, gb = np.meshgrid(grid, grid)  # (n, n): column index along right, row index along up
    cells = {1: (0, 0), 2: (1, 0), 3: (2, 0), 4: (0, 1), 5: (1, 1), 6: (2, 1)}
    atlas = np.zeros((2 * CELL_PX, 3 * CELL_PX, 3), dtype=np.uint8)
    verts, uvs, faces = [], [], []
    for normal_t, value in FACE_VALUES:
        normal = np.array(normal_t, dtype=np.float64)
        right, up = _face_frame(normal)
        flat = ga.reshape(-1, 1) * right + gb.reshape(-1, 1) * up + half * normal
        inner = np.clip(flat, -(half - edge_radius), half - edge_radius)
        offset = flat - inner
        rounded = inner + edge_radius * offset / np.linalg.norm(offset, axis=1, keepdims=True)
        col, row = cells[value]
        u = (col + (ga.reshape(-1) + half) / size) / 3.0
        v = 1.0 - (row + (half - gb.reshape(-1)) / size) / 2.0
        base = sum(len(x) for x in verts)
        idx = base + np.arange(n * n).reshape(n, n)
        q00, q10, q11, q01 = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
        faces.append(np.stack([q00, q10, q11], -1).reshape(-1, 3))
        faces.append(np.stack([q00, q11, q01], -1).reshape(-1, 3))
        verts.append(rounded)
        uvs.append(np.stack([u, v], axis=1))
        atlas[row * CELL_PX : (row + 1) * CELL_PX, col * CELL_PX : (col + 1) * CELL_PX] = _face_texture(
            normal, value, half, rng
        )
    vertices = np.concatenate(verts)
    # Seam vertices computed from different faces must be bit-identical to weld.
    vertices = np.round(vertices, 12)
    return AssetMesh(vertices, np.concatenate(faces), uv=np.concatenate(uvs), texture=atlas)
