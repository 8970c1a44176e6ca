"""The checks an imported mesh must pass: some surface, a tabletop size, a usable volume.

Each refusal is a MeshInputError naming the file, what is wrong and the fix; the size
check names the --units (or USD metersPerUnit) that would fit.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from synthgen.assets.exchange.load import SourceUnits
from synthgen.assets.mesh import AssetMesh, MeshInputError
from synthgen.assets.registry import UNITS_TO_METRES

__all__ = ["TABLETOP_DIAMETER_RANGE", "check_closed", "check_surface", "check_tabletop"]

log = logging.getLogger(__name__)

TABLETOP_DIAMETER_RANGE = (0.005, 2.0)  # metres: what tabletop pose estimation can hold


def _num(x: float) -> float:
    """A length rounded to 4 significant digits for messages (40.0, 0.04)."""
    return float(f"{x:.4g}")


def check_tabletop(diameter_m: float, path: Path, source: SourceUnits) -> None:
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


def check_surface(mesh: AssetMesh, path: Path) -> None:
    """Refuse a mesh whose faces all have zero area (also with clean=False)."""
    v = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    if not (area > 0).any():
        raise MeshInputError(
            f"{path}: all {len(area)} faces have zero area (degenerate: collinear or repeated vertices); "
            "export the mesh again"
        )


def check_closed(mesh: AssetMesh, path: Path, name: str) -> None:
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
