"""Measurements of a mesh, cached on disk by the mesh's content.

Every render worker builds each class's sampler geometry when it starts. Three of its
measurements need trimesh: whether the mesh is a closed volume, its diameter (through
the convex hull) and its inner radius (the signed distance from the model origin to the
collision proxy). Importing trimesh, with the scipy and networkx modules it pulls in,
takes 1-2 s of every fresh process, more than the measurements themselves. They are
pure functions of the mesh, so each is computed once per mesh and read back from
$SYNTHGEN_CACHE/mesh_facts/<digest>.json after that (synthgen.assets.registry.cache_dir).

The digest covers the vertices, the faces and FACTS_VERSION: a changed mesh, or a
changed way of measuring (bump FACTS_VERSION), never reads an old value. A cache file
that cannot be read is measured again and rewritten; one that cannot be written (a
read-only home) only costs the measurement in the next process.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.files import atomic_open

__all__ = ["FACTS_VERSION", "cached_fact", "mesh_digest"]

FACTS_VERSION = 1

log = logging.getLogger(__name__)
_LOCK = threading.Lock()
_READ: dict[Path, dict[str, Any]] = {}  # facts files read (or written) by this process


def mesh_digest(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Hex digest of a mesh's vertices (as float64) and faces (as int64), with FACTS_VERSION."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    h = hashlib.blake2b(digest_size=20)
    h.update(f"synthgen mesh facts v{FACTS_VERSION} {v.shape} {f.shape}".encode())
    h.update(v.tobytes())
    h.update(f.tobytes())
    return h.hexdigest()


def _facts_path(digest: str) -> Path:
    from synthgen.assets.registry import cache_dir

    return cache_dir() / "mesh_facts" / f"{digest}.json"


def _read(path: Path) -> dict[str, Any]:
    if path in _READ:
        return _READ[path]
    try:
        facts = json.loads(path.read_text())
        if not isinstance(facts, dict):
            raise ValueError("not a JSON object")
    except FileNotFoundError:
        facts = {}
    except (OSError, ValueError) as exc:
        log.warning("%s: unreadable (%s); the mesh is measured again and the file rewritten", path, exc)
        facts = {}
    _READ[path] = facts
    return facts


def cached_fact(digest: str, name: str, measure: Callable[[], Any]) -> Any:
    """The fact `name` of a mesh: read from its facts file, or `measure()` and stored there.

    Args:
        digest: the mesh's `mesh_digest` (computed once by a caller asking several facts).
        name: the fact's key in the file ("is_volume", "diameter", "inner_radius").
        measure: computes the fact; its value must be JSON (a bool, int or float: floats
            come back bit for bit, as JSON writes their shortest exact repr).
    """
    path = _facts_path(digest)
    with _LOCK:
        facts = _read(path)
        if name in facts:
            return facts[name]
    value = measure()
    with _LOCK:
        facts = dict(_read(path))
        facts[name] = value
        _READ[path] = facts
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_open(path, "w", fsync=False) as fh:
                json.dump(facts, fh, indent=1, sort_keys=True)
        except OSError as exc:
            log.info("%s: not written (%s); the next process measures again", path, exc)
    return value
