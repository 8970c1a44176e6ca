"""Measurements every asset carries: diameter, bounding box, model points.

BOP definitions (bop_toolkit misc.calc_pts_diameter, models_info.json): the diameter
is the largest distance between any two vertices; the bounding box is (min, size).
"""

from __future__ import annotations

import numpy as np

from synthgen.assets.mesh import AssetMesh

__all__ = ["bounding_box", "check_watertight", "mesh_diameter", "sample_model_points"]


_PDIST_MAX_HULL = 5000  # hull vertices whose pairwise distances fit in memory (~100 MB)


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest vertex-to-vertex distance, metres (BOP's diameter), exact.

    The farthest pair of a point set lies on its convex hull (trimesh). Small hulls are
    searched with pdist; large ones (a dense smooth scan can have 1e5 hull vertices)
    blockwise, sorted by distance from the box centre and pruned with
    |p - q| <= |p - c| + |q - c|, so memory stays bounded.

    Args:
        vertices: (n, 3) float, metres.
    """
    import trimesh
    from scipy.spatial.distance import pdist

    hull = np.asarray(trimesh.PointCloud(np.asarray(vertices, dtype=np.float64)).convex_hull.vertices)
    if len(hull) <= _PDIST_MAX_HULL:
        return float(pdist(hull).max())
    centre = (hull.min(axis=0) + hull.max(axis=0)) / 2.0
    radius = np.linalg.norm(hull - centre, axis=1)
    order = np.argsort(-radius)
    hull, radius = hull[order], radius[order]
    best, probe = 0.0, hull[0]
    for _ in range(3):  # farthest-point walk: a good lower bound to prune with
        dist = np.linalg.norm(hull - probe, axis=1)
        far = int(np.argmax(dist))
        best, probe = max(best, float(dist[far])), hull[far]
    sq = np.einsum("ij,ij->i", hull, hull)
    step = max(1, 4_000_000 // len(hull))  # ~32 MB of distances per block
    for start in range(0, len(hull), step):
        if 2.0 * radius[start] <= best:  # every later pair is at most 2 * radius[start] apart
            break
        block, rest = hull[start : start + step], hull[start:]
        d2 = sq[start : start + step, None] + sq[None, start:] - 2.0 * (block @ rest.T)
        i, j = np.unravel_index(int(np.argmax(d2)), d2.shape)
        best = max(best, float(np.linalg.norm(block[i] - rest[j])))  # exact, not the expanded form
    return best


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
