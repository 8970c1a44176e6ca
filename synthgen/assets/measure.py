"""Measurements every asset carries: diameter, bounding box, model points.

BOP definitions (bop_toolkit misc.calc_pts_diameter, models_info.json): the diameter
is the largest distance between any two vertices; the bounding box is (min, size).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from synthgen.assets.mesh import AssetMesh

__all__ = [
    "CollisionMeshError",
    "CollisionProxy",
    "bounding_box",
    "check_watertight",
    "collision_proxy",
    "mesh_diameter",
    "sample_model_points",
]

log = logging.getLogger(__name__)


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

    with np.errstate(invalid="ignore", divide="ignore"):  # trimesh's hull of a flat set divides by volume 0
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


class CollisionMeshError(RuntimeError):
    """A class's mesh cannot be intersected exactly, not even through a proxy.

    It recurs on every sample of every shard, so the render pipeline does not retry it.
    """


@dataclass(frozen=True, eq=False)
class CollisionProxy:
    """The closed mesh used for a class's exact collision tests.

    Attributes:
        kind: "mesh" (the mesh as is), "repaired" (trimesh repair: merged vertices,
            consistent outward winding, holes filled) or "convex_hull" (its convex hull).
        vertices: (n, 3) float64, metres, model frame.
        faces: (m, 3) int, outward winding.
        manifold: the same as a manifold3d.Manifold (positive volume).
    """

    kind: str
    vertices: np.ndarray
    faces: np.ndarray
    manifold: Any


def _as_manifold(vertices: np.ndarray, faces: np.ndarray):
    """manifold3d.Manifold of a mesh, or None when manifold3d rejects it or it is inside out."""
    import manifold3d

    if len(faces) < 4:
        return None
    try:
        mesh = manifold3d.Mesh(
            vert_properties=np.ascontiguousarray(vertices, dtype=np.float32),
            tri_verts=np.ascontiguousarray(faces, dtype=np.uint32),
        )
        result = manifold3d.Manifold(mesh)
        ok = result.status() == manifold3d.Error.NoError and result.volume() > 0
    except Exception:  # manifold3d.ManifoldError: "Not manifold" (open edges, flipped faces)
        return None
    return result if ok else None


def _repaired(vertices: np.ndarray, faces: np.ndarray):
    """trimesh repair: merge vertices, drop degenerate and duplicate faces, fix winding and
    normals (outward), fill holes. Returns the trimesh.Trimesh (maybe still not closed)."""
    import trimesh

    tm = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=True)
    tm.merge_vertices()
    tm.update_faces(tm.nondegenerate_faces())
    tm.update_faces(tm.unique_faces())
    tm.remove_unreferenced_vertices()
    trimesh.repair.fix_winding(tm)
    trimesh.repair.fill_holes(tm)
    trimesh.repair.fix_normals(tm)
    if tm.is_watertight and tm.volume < 0:
        tm.invert()
    return tm


def collision_proxy(vertices: np.ndarray, faces: np.ndarray, name: str) -> CollisionProxy:
    """A closed stand-in for a class's mesh in exact (manifold3d) intersection tests.

    Real scans are often not manifold (open holes, inconsistently wound faces; BOP's LM-O
    has three such models), and manifold3d refuses them. In order of preference:
    the mesh as is; the trimesh-repaired mesh (see `_repaired`); its convex hull, which is
    always closed. The hull is a superset of the object, so the test stays conservative:
    no interpenetration can pass, at worst some near placements of concave objects are
    rejected. Anything but "mesh" is logged as a warning naming the class.

    Args:
        vertices: (n, 3) float, metres. faces: (m, 3) int.
        name: the class, for messages.

    Raises:
        CollisionMeshError: not even the convex hull is a solid (a flat or degenerate mesh).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    manifold = _as_manifold(vertices, faces)
    if manifold is not None:
        return CollisionProxy("mesh", vertices, faces, manifold)
    try:
        tm = _repaired(vertices, faces)
        manifold = _as_manifold(tm.vertices, tm.faces)
    except Exception:  # a repair that fails leaves the hull
        manifold = None
    if manifold is not None:
        log.warning("class %r: mesh is not manifold (or inside out); exact collisions use its repaired mesh", name)
        return CollisionProxy("repaired", np.asarray(tm.vertices), np.asarray(tm.faces), manifold)
    import trimesh  # only for meshes manifold3d refuses: a closed mesh's proxy needs no trimesh

    try:
        with np.errstate(invalid="ignore", divide="ignore"):  # the hull of a flat mesh has volume 0
            hull = trimesh.convex.convex_hull(vertices)
        manifold = _as_manifold(hull.vertices, hull.faces)
    except Exception as exc:
        manifold, reason = None, f"{type(exc).__name__}: {' '.join(str(exc).split())[:120]}"
    else:
        reason = "its convex hull is not a solid"
    if manifold is None:
        raise CollisionMeshError(
            f"class {name!r}: mesh ({len(vertices)} vertices, {len(faces)} faces) cannot be intersected "
            f"for the exact collision test, not even as its convex hull ({reason}); fix the mesh "
            f"(re-import it closed) or set pose.collision: sphere"
        )
    log.warning(
        "class %r: mesh is not manifold and trimesh repair cannot close it; exact collisions use its "
        "convex hull (conservative: some near placements are rejected)",
        name,
    )
    return CollisionProxy("convex_hull", np.asarray(hull.vertices), np.asarray(hull.faces), manifold)
