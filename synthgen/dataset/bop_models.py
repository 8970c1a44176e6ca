"""A BOP models folder -> synthgen classes with BOP's ids, units and symmetries.

`synthgen assets import-bop MODELS_DIR --into DIR`: each obj_XXXXXX.ply becomes a class
through synthgen.assets.importer.import_mesh, with class_id = its obj_id, units mm, the
model frame kept and the symmetries of models_info.json (converted by
synthgen.dataset.bop_io.symmetries_from_bop, the one place BOP units become metres). A
dataset rendered from them carries the real split's obj_ids (docs/architecture.md, "Assets").
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

from synthgen.assets.importer import import_mesh, known_classes
from synthgen.dataset.bop_io import MM_PER_M, symmetries_from_bop

__all__ = ["import_bop_models"]

log = logging.getLogger(__name__)

_BOP_MODEL_RE = re.compile(r"^obj_(\d{6})\.ply$")


def import_bop_models(
    models_dir: Path | str,
    into: Path | str,
    prefix: str | None = None,
    points: int = 10_000,
) -> list[Path]:
    """Import every obj_XXXXXX.ply of a BOP models folder as a class with BOP's id.

    Each class: class_id = its obj_id, units mm, name f"{prefix}_{obj_id}", the file's
    model frame kept (no recentring, so BOP poses apply unchanged), and the symmetries of
    models_info.json beside the meshes converted to metres. A class id may equal a
    built-in's; a scene listing both is refused by scene validation.

    Args:
        models_dir: the BOP models folder (obj_XXXXXX.ply, models_info.json; mm).
        into: folder of user metadata files (created if missing).
        prefix: class-name prefix; default the models folder's parent name, lower-cased
            (e.g. "lmo" for lmo/models), other characters than [a-z0-9_] made '_'.
        points: model points sampled per class.

    Returns:
        The metadata files written, by obj_id.

    Raises:
        FileNotFoundError: no such folder, or no models_info.json in it.
        ValueError: no obj_XXXXXX.ply, a mesh without a models_info entry, bad symmetries,
            or a name / id already in INTO (all checked before anything is written).
    """
    import json

    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise FileNotFoundError(f"{models_dir}: no such BOP models folder (expected e.g. lmo/models)")
    info_path = models_dir / "models_info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: missing (a BOP models folder holds models_info.json beside the meshes)")
    try:
        models_info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{info_path}: not valid JSON ({exc})") from exc
    if not isinstance(models_info, dict):
        raise ValueError(f"{info_path}: expected a mapping of obj_id -> model info")
    if prefix is None:
        prefix = models_dir.resolve().parent.name
    prefix = re.sub(r"[^a-z0-9_]", "_", prefix.lower())
    if not prefix:
        raise ValueError(f"--prefix {prefix!r}: expected a non-empty class-name prefix, e.g. 'lmo'")
    meshes = sorted(p for p in models_dir.iterdir() if _BOP_MODEL_RE.match(p.name))
    if not meshes:
        raise ValueError(f"{models_dir}: no obj_XXXXXX.ply meshes (expected a BOP models folder)")
    plan = []
    for ply in meshes:
        obj_id = int(_BOP_MODEL_RE.match(ply.name).group(1))
        entry = models_info.get(str(obj_id))
        if not isinstance(entry, dict):
            raise ValueError(f"{info_path}: no entry {str(obj_id)!r} for {ply.name} (expected one per mesh)")
        symmetry = symmetries_from_bop(entry, f"{info_path}: {obj_id}")
        plan.append((ply, obj_id, entry, symmetry))
    taken = known_classes(Path(into))
    taken_ids = {cid: where for cid, where in taken.values() if cid is not None}
    for _, obj_id, _, _ in plan:
        name = f"{prefix}_{obj_id}"
        if name in taken or (Path(into) / name).exists():
            raise ValueError(f"{into}: class {name!r} already exists (delete it, or choose another --prefix)")
        if obj_id in taken_ids:
            raise ValueError(
                f"{into}: class_id {obj_id} already used by {taken_ids[obj_id]} "
                "(import into another --into folder: ids need be unique within one folder)"
            )
    written = []
    for ply, obj_id, entry, symmetry in plan:
        meta = import_mesh(
            ply,
            f"{prefix}_{obj_id}",
            units="mm",
            into=into,
            class_id=obj_id,
            points=points,
            clean=False,
            symmetry=symmetry,
            recentre=False,
            builtin_ids_taken=False,
            source_note=f"BOP model {models_dir.resolve().parent.name}/{models_dir.name}/{ply.name}",
        )
        _warn_diameter(meta, entry, info_path, obj_id)
        written.append(meta)
    return written


def _warn_diameter(meta: Path, entry: dict[str, Any], info_path: Path, obj_id: int) -> None:
    """Log a warning when the measured diameter differs from models_info's by more than 1 %."""
    from synthgen.assets.registry import parse_metadata

    stated = entry.get("diameter")
    if not isinstance(stated, int | float) or stated <= 0:
        return
    measured = parse_metadata(meta).diameter
    stated_m = float(stated) / MM_PER_M
    if abs(measured - stated_m) > 0.01 * stated_m:
        log.warning("%s: %d: diameter %g mm, measured %g mm", info_path, obj_id, stated, measured * MM_PER_M)
