"""Measurements every asset carries: diameter, bounding box, model points.

BOP definitions (bop_toolkit misc.calc_pts_diameter, models_info.json): the diameter
is the largest distance between any two vertices; the bounding box is (min, size).
"""

from __future__ import annotations

import numpy as np

from synthgen.assets.mesh import AssetMesh

__all__ = ["bounding_box", "check_watertight", "mesh_diameter", "sample_model_points"]


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest vertex-to-vertex distance, metres, measured by trimesh on the convex hull.

    Args:
        vertices: (n, 3) float, metres.
    """
    import trimesh
    from scipy.spatial.distance import pdist

    hull = trimesh.PointCloud(np.asarray(vertices, dtype=np.float64)).convex_hull
    return float(pdist(hull.vertices).max())


def bounding_box(vertices: np.ndarray) -> tuple[list[float], list[float]]:
    """Axis-aligned box as BOP writes it: (min_xyz, size_xyz), metres."""
    lo = vertices.min(axis=0)
    return lo.tolist(), (vertices.max(axis=0) - lo).tolist()


def sample_model_points(mesh: AssetMesh, count: int = 10_000, seed: int = 0) -> np.ndarray:
    """Poisson-disk samples of the surface, exactly `count` points, deterministic in `seed`.

    Uses trimesh's seeded Poisson-disk sampler (dense uniform samples thinned to a
    minimum spacing; pymeshlab's sampler is unseeded, so it is not used here). When
    thinning leaves fewer than `count`, the rest are seeded area-weighted samples.

    Returns:
        (count, 3) float64 points on the surface, metres.
    """
    import trimesh

    vertices, faces = mesh.welded()
    tm = trimesh.Trimesh(vertices, faces, process=False)
    points, _ = trimesh.sample.sample_surface_even(tm, count, seed=seed)
    points = np.asarray(points, dtype=np.float64)[:count]
    if len(points) < count:
        extra, _ = trimesh.sample.sample_surface(tm, count - len(points), seed=seed + 1)
        points = np.concatenate([points, extra])
    return points


def check_watertight(mesh: AssetMesh, name: str) -> None:
    """Raise ValueError naming the asset when its welded geometry is not watertight."""
    import trimesh

    vertices, faces = mesh.welded()
    tm = trimesh.Trimesh(vertices, faces, process=False)
    if not tm.is_watertight:
        raise ValueError(
            f"asset {name!r}: mesh is not watertight after welding UV seams "
            f"({len(faces)} faces); close its holes (pymeshlab meshing_close_holes)"
        )
