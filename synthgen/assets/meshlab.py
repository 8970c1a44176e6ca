"""pymeshlab for the asset builders: importing it next to bpy, and the one mesh decimation.

The pymeshlab and bpy wheels both bundle libembree4.so.4. The dynamic loader keeps
whichever copy loads first, and bpy needs the newer one (it fails with "undefined
symbol: rtcGetSceneTraversable" after pymeshlab's). Loading bpy's copy first lets
both work; pymeshlab runs fine on the newer Embree.

`decimate` is the quadric edge collapse every asset goes through when it has too many
faces (the built-in animals above 20 000, imported meshes with --decimate), with one set
of parameters (DECIMATION_PARAMETERS), chosen for meshes that are rendered, rasterised
into silhouettes and intersected for collisions:
    qualitythr 0.5       penalise collapses that leave thin triangles harder than
                         MeshLab's 0.3 (silhouette and depth rasters like round triangles);
    preservenormal       refuse collapses that flip a face, so the outward winding that
                         back-face culling (silhouette closed=True) relies on survives;
    preserveboundary     keep an open mesh's rim where it is (imports may be open);
    optimalplacement     put each merged vertex at its quadric optimum (least error);
    planarquadric off    no extra constraints on flat regions: the budget goes where the
                         surface curves, and flat areas look the same with few faces;
    preservetopology     (untextured) no collapse may change the genus or split the
                         surface, so a watertight mesh stays watertight (collision tests
                         and culling need closed meshes); the texture-aware filter has
                         no such option;
    autoclean            (untextured) drop the degenerate faces and unreferenced vertices
                         a collapse leaves behind.
These are the parameters the built-in animals have always been decimated with (their
meshes are unchanged); imported meshes used to take qualitythr 0.3, planarquadric on,
no topology check (and, textured, no normal check).
"""

from __future__ import annotations

import ctypes
import importlib.util
from pathlib import Path
from typing import Any

__all__ = ["DECIMATION_PARAMETERS", "decimate", "import_pymeshlab"]

DECIMATION_PARAMETERS: dict[str, Any] = {
    "qualitythr": 0.5,
    "preservenormal": True,
    "preserveboundary": True,
    "optimalplacement": True,
    "planarquadric": False,
}
_UNTEXTURED_ONLY: dict[str, Any] = {"preservetopology": True, "autoclean": True}


def import_pymeshlab():
    """The pymeshlab module, with bpy's Embree preloaded when bpy is installed."""
    spec = importlib.util.find_spec("bpy")
    if spec is not None and spec.submodule_search_locations:
        lib = Path(next(iter(spec.submodule_search_locations))) / "lib" / "libembree4.so.4"
        if lib.exists():
            ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    import pymeshlab

    return pymeshlab


def decimate(ms: Any, target_faces: int, textured: bool = False) -> None:
    """Quadric edge collapse of `ms`'s current mesh to about `target_faces` faces, in place.

    Args:
        ms: a pymeshlab.MeshSet (from import_pymeshlab()).
        target_faces: the face count to reach (a mesh with fewer is left as it is by MeshLab).
        textured: the mesh carries wedge tex coords to keep: the texture-aware collapse
            (same DECIMATION_PARAMETERS, without the untextured-only topology check).
    """
    if textured:
        ms.meshing_decimation_quadric_edge_collapse_with_texture(
            targetfacenum=int(target_faces), **DECIMATION_PARAMETERS
        )
    else:
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(target_faces), **DECIMATION_PARAMETERS, **_UNTEXTURED_ONLY
        )
