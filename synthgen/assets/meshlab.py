"""Import pymeshlab so that bpy can still be imported later in the same process.

The pymeshlab and bpy wheels both bundle libembree4.so.4. The dynamic loader keeps
whichever copy loads first, and bpy needs the newer one (it fails with "undefined
symbol: rtcGetSceneTraversable" after pymeshlab's). Loading bpy's copy first lets
both work; pymeshlab runs fine on the newer Embree.
"""

from __future__ import annotations

import ctypes
import importlib.util
from pathlib import Path

__all__ = ["import_pymeshlab"]


def import_pymeshlab():
    """The pymeshlab module, with bpy's Embree preloaded when bpy is installed."""
    spec = importlib.util.find_spec("bpy")
    if spec is not None and spec.submodule_search_locations:
        lib = Path(next(iter(spec.submodule_search_locations))) / "lib" / "libembree4.so.4"
        if lib.exists():
            ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    import pymeshlab

    return pymeshlab
