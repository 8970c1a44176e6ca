"""Turntable contact sheets of assets, drawn with the numpy rasteriser (no renderer needed).

Each asset is seen from `views` azimuths around its +z axis at a fixed elevation (and,
for the die, from above and below too), shaded with a Lambert key light plus ambient,
coloured by its texture or vertex colours, supersampled 2x against jagged edges.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from synthgen.assets.mesh import AssetMesh, sample_texture
from synthgen.core.colour import linear_to_srgb_u8, srgb_to_linear
from synthgen.core.files import write_image_atomic
from synthgen.core.geometry import project_points, transform_points
from synthgen.core.raster import zbuffer

__all__ = ["draw_mesh", "draw_scene", "look_at", "turntable_sheet"]


def look_at(
    position: np.ndarray, target: np.ndarray | None = None, up=(0.0, 0.0, 1.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Pose (R, t) of a camera at `position` looking at `target`, OpenCV axes, world up `up`."""
    target = np.zeros(3) if target is None else np.asarray(target, dtype=np.float64)
    position = np.asarray(position, dtype=np.float64)
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(forward, (0.0, 1.0, 0.0))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ position


def _shade_mesh(
    mesh: AssetMesh, R: np.ndarray, t: np.ndarray, K: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Linear-light colour (h, w, 3) and depth (h, w; inf where empty) of one posed mesh."""
    width, height = size
    cam = transform_points(mesh.vertices, R, t)
    uv = project_points(cam, K)
    face_map, bary = zbuffer(uv[mesh.faces], cam[mesh.faces][..., 2], (height, width))
    hit = face_map >= 0
    color = np.zeros((height, width, 3))
    depth = np.full((height, width), np.inf)
    if not hit.any():
        return color, depth
    f = face_map[hit]
    w = bary[hit]
    corners = mesh.faces[f]
    if mesh.texture is not None and mesh.uv is not None:
        tex_uv = np.einsum("kj,kjc->kc", w, mesh.uv[corners])
        albedo = srgb_to_linear(sample_texture(mesh.texture, tex_uv))
    else:
        colors = srgb_to_linear(mesh.vertex_rgb())
        albedo = np.einsum("kj,kjc->kc", w, colors[corners])
    tri = cam[corners]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-30
    normal[np.einsum("ij,ij->i", normal, tri[:, 0]) > 0] *= -1  # face the camera
    key = np.array([-0.45, -0.6, -0.66])
    key /= np.linalg.norm(key)
    shade = 0.32 + 0.68 * np.clip(normal @ key, 0, None) + 0.12 * np.clip(-normal[:, 2], 0, None)
    color[hit] = albedo * shade[:, None]
    depth[hit] = 1.0 / np.einsum("kj,kj->k", w, 1.0 / tri[..., 2])
    return color, depth


def draw_scene(
    objects: list[tuple[AssetMesh, np.ndarray, np.ndarray]], K: np.ndarray, size: tuple[int, int],
    background: tuple[int, int, int] | np.ndarray = (245, 245, 245),
) -> np.ndarray:  # fmt: skip
    """Shaded sRGB image (height, width, 3) uint8 of posed meshes (mesh, R, t), depth-tested.

    `background` is a colour or an (height, width, 3) uint8 image.
    """
    width, height = size
    bg = np.asarray(background, dtype=np.float64)
    image = np.broadcast_to(srgb_to_linear(bg.astype(np.uint8)), (height, width, 3)).copy()
    nearest = np.full((height, width), np.inf)
    for mesh, R, t in objects:
        color, depth = _shade_mesh(mesh, R, t, K, size)
        closer = depth < nearest
        image[closer] = color[closer]
        nearest[closer] = depth[closer]
    return linear_to_srgb_u8(image)


def draw_mesh(
    mesh: AssetMesh, R: np.ndarray, t: np.ndarray, K: np.ndarray, size: tuple[int, int],
    background: tuple[int, int, int] = (245, 245, 245),
) -> np.ndarray:  # fmt: skip
    """Shaded sRGB image (height, width, 3) uint8 of one posed mesh (x_cam = R x + t)."""
    return draw_scene([(mesh, R, t)], K, size, background)


def _views(elevation_deg: float, views: int, top_and_bottom: bool) -> list[np.ndarray]:
    directions = []
    el = np.radians(elevation_deg)
    for az in np.radians(np.arange(views) * 360.0 / views - 90.0):
        directions.append(np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]))
    if top_and_bottom:
        directions += [np.array([0.2, -0.35, 1.0]), np.array([-0.2, 0.35, -1.0])]
    return [d / np.linalg.norm(d) for d in directions]


def turntable_sheet(
    meshes: list[tuple[str, AssetMesh]], out: str | Path, views: int = 6, cell: int = 220,
    elevation_deg: float = 20.0, top_and_bottom: bool = False,
) -> Path:  # fmt: skip
    """Write a PNG with one row per asset, `views` turntable views each, labelled.

    Args:
        meshes: (label, mesh) pairs; meshes in metres, centred.
        out: PNG path. cell: pixels per view.
    """
    from PIL import Image, ImageDraw

    ss = 2
    label_h = 22
    n_cols = views + (2 if top_and_bottom else 0)
    sheet = Image.new("RGB", (n_cols * cell, len(meshes) * (cell + label_h)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for row, (label, mesh) in enumerate(meshes):
        radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
        distance = 6.0 * radius
        f = ss * cell * 0.46 * np.sqrt(distance**2 - radius**2) / radius
        K = np.array([[f, 0, ss * cell / 2 - 0.5], [0, f, ss * cell / 2 - 0.5], [0, 0, 1]])
        y0 = row * (cell + label_h)
        extent = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
        dims = " x ".join(f"{1000 * e:.0f}" for e in extent)
        draw.text((6, y0 + 5), f"{label}   ({dims} mm)", fill=(20, 20, 20))
        for col, direction in enumerate(_views(elevation_deg, views, top_and_bottom)):
            R, t = look_at(direction * distance)
            img = draw_mesh(mesh, R, t, K, (ss * cell, ss * cell))
            tile = Image.fromarray(img).resize((cell, cell), Image.LANCZOS)
            sheet.paste(tile, (col * cell, y0 + label_h))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_image_atomic(out, sheet)
    return out
