"""Read any supported mesh file as one AssetMesh in metres (the readers' dispatcher).

The suffix picks the reader (synthgen.assets.exchange.formats checks first that the
content matches it); the parts it returns are merged by the colour rules of
synthgen.assets.exchange and scaled to metres.

Units rule: coordinates are multiplied by `UNITS_TO_METRES[units]`, except for a USD stage
that authors `metersPerUnit`: that value is authoritative and `units` is ignored (a
warning is logged when they disagree). A stage without an authored metersPerUnit uses
`units` (not USD's cm fallback), so every format follows the same flag and the tabletop
size check catches a wrong guess.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synthgen.assets.exchange.formats import check_source
from synthgen.assets.exchange.obj_gltf import read_obj_gltf_parts
from synthgen.assets.exchange.parts import merge_parts
from synthgen.assets.exchange.ply import read_ply_parts
from synthgen.assets.exchange.usd import read_usd_parts
from synthgen.assets.mesh import AssetMesh, MeshInputError
from synthgen.assets.registry import UNITS_TO_METRES

__all__ = ["SourceUnits", "read_mesh_and_units", "read_mesh_file", "unit_scale"]

log = logging.getLogger(__name__)

_USD_UNITS = {1.0: "m", 0.01: "cm", 0.001: "mm"}


@dataclass(frozen=True)
class SourceUnits:
    """How the file's coordinates became metres."""

    scale: float  # metres per source unit
    label: str  # what the metadata's `units` records (one of UNITS_TO_METRES)
    stage_mpu: float | None  # a USD stage's authored metersPerUnit, else None


def unit_scale(units: str, path: Path) -> float:
    """Metres per unit of `units` (one of UNITS_TO_METRES); a ValueError naming `path` otherwise."""
    if units not in UNITS_TO_METRES:
        raise ValueError(f"{path}: --units {units!r} unknown (expected one of {', '.join(UNITS_TO_METRES)})")
    return UNITS_TO_METRES[units]


def read_mesh_and_units(path: Path, units: str) -> tuple[AssetMesh, SourceUnits]:
    """`read_mesh_file`, and how its coordinates became metres (module doc: units rule).

    Returns:
        The mesh in metres, and the SourceUnits that scaled it (the metadata's `units`;
        the tabletop check names a better unit with them).
    """
    path = check_source(path)
    scale = unit_scale(units, path)
    suffix = path.suffix.lower()
    stage_mpu = None
    if suffix == ".ply":
        parts = read_ply_parts(path)
    elif suffix in (".obj", ".glb", ".gltf"):
        parts = read_obj_gltf_parts(path)
    else:
        parts, stage_mpu = read_usd_parts(path)
    source = SourceUnits(scale, units, None)
    if stage_mpu is not None:
        label = next((u for m, u in _USD_UNITS.items() if abs(stage_mpu - m) <= 1e-9 * m), "m")
        if label != units:
            log.warning("%s: stage metersPerUnit %g overrides --units %s", path, stage_mpu, units)
        source = SourceUnits(stage_mpu, label, stage_mpu)
    mesh = merge_parts(parts, path)
    _check_finite(mesh, path)
    return mesh.transformed(scale=source.scale), source


def _check_finite(mesh: AssetMesh, path: Path) -> None:
    """Refuse NaN/inf vertices: dropping them would cut holes where the scan has its bug."""
    finite = np.isfinite(mesh.vertices).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise MeshInputError(
            f"{path}: {len(bad)} of {len(finite)} vertices have NaN or inf coordinates (first: vertex {bad[0]}); "
            "fix or re-export the mesh (NaNs often come from a failed normalisation or unit conversion)"
        )


def read_mesh_file(path: Path | str, units: str = "m") -> AssetMesh:
    """Read an OBJ, PLY, GLB/glTF or USD/USDA/USDC/USDZ file as one AssetMesh in metres.

    Args:
        path: the mesh file; its suffix picks the reader
            (synthgen.assets.exchange.formats.SUPPORTED_SUFFIXES).
        units: length unit of the file's coordinates, one of UNITS_TO_METRES. A USD stage
            that authors metersPerUnit overrides it (module doc).

    Returns:
        The file's meshes concatenated in their world frame, scaled to metres, with one
        texture + per-vertex UVs or vertex colours (synthgen.assets.exchange: colour
        rules). Not recentred.

    Raises:
        MeshFileNotFoundError: the file does not exist.
        MeshInputError: unsupported suffix, content of another format, unreadable or
            empty file, NaN/inf vertices.
        ValueError: unknown units.
    """
    return read_mesh_and_units(Path(path), units)[0]
