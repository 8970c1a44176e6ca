"""Import a user's mesh file (OBJ, PLY, GLB/glTF, USD/USDZ) as an object class.

`import_mesh` runs the pipeline, one module per step, and writes `INTO/NAME.yaml` +
`INTO/NAME/` (docs/architecture.md, "Assets"):
    read     synthgen.assets.exchange (one reader per format; the colour and units
             rules): the file as one AssetMesh in metres;
    repair   synthgen.assets.repair: clean, close small holes, decimate (pymeshlab);
    check    synthgen.assets.import_checks: some surface, a tabletop size, a volume that
             poses can be collision-checked against;
    measure  synthgen.assets.measure: diameter, bounding box, model points;
    write    here, with the class name and id checks: metadata and files, atomically.

Bad inputs: every problem with the file is a MeshInputError naming the file, what is
wrong and the fix (missing file, unsupported suffix, content of another format, no
faces, NaN/inf vertices, zero-area faces only, a size outside
import_checks.TABLETOP_DIAMETER_RANGE, which names the --units that fits). Repairs log a
warning: small holes closed, duplicate and zero-area faces dropped (clean=True). A mesh
left open or non-manifold is imported with a warning when the pipeline can use it, and
refused when no solid collision stand-in exists (import_checks.check_closed says why).
A missing or unreadable texture (PLY TextureFile, OBJ map_Kd, also a missing MTL)
imports without the texture, with a warning naming the image: the geometry, which
annotations and collisions depend on, is intact, and the class can be imported again
once the image is restored.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.assets.exchange.formats import check_source
from synthgen.assets.exchange.load import SourceUnits, read_mesh_and_units, unit_scale
from synthgen.assets.import_checks import check_closed, check_surface, check_tabletop
from synthgen.assets.measure import bounding_box, mesh_diameter, sample_model_points
from synthgen.assets.mesh import AssetMesh, save_asset_mesh
from synthgen.assets.registry import UNITS_TO_METRES, builtin_meta_dir, write_metadata
from synthgen.assets.repair import clean_mesh, decimate_mesh
from synthgen.core.files import atomic_open, fsync_dir, temp_path

__all__ = ["import_mesh", "known_classes"]

log = logging.getLogger(__name__)

_NAME_RE = re.compile(r"^[a-z0-9_]+$")
_FIRST_USER_CLASS_ID = 1000


def import_mesh(
    path: Path | str,
    name: str,
    units: str = "m",
    into: Path | str = "assets_user",
    decimate: int | None = None,
    class_id: int | None = None,
    points: int = 10_000,
    clean: bool = True,
    symmetry: dict[str, list] | None = None,
    recentre: bool = True,
    builtin_ids_taken: bool = True,
    source_note: str | None = None,
) -> Path:
    """Import a mesh file as a new object class: INTO/NAME.yaml + INTO/NAME/.

    Pipeline: read (to metres, synthgen.assets.exchange.load) -> clean (optional) ->
    decimate to about `decimate` faces (optional) -> recentre on the bounding-box centre
    -> tabletop size check -> measure diameter and bbox -> write NAME/mesh.ply
    (+ texture.png), NAME/model_points_{points}.npy (Poisson-disk) and NAME.yaml.
    Everything is written in a temporary folder inside INTO and renamed into place, so a
    failed import leaves INTO as it was. What each bad input gives: module doc, "Bad
    inputs".

    Args:
        path: the mesh file (synthgen.assets.exchange.formats.SUPPORTED_SUFFIXES).
        name: class name, lower-case letters, digits and '_'; not already in INTO or
            among the built-in classes.
        units: unit of the file's coordinates (m, cm, mm); a USD stage's metersPerUnit wins.
        into: folder of user metadata files (created if missing).
        decimate: target face count, or None to keep the mesh as it is.
        class_id: integer id, or None for the smallest unused id >= 1000 (INTO and built-ins).
        points: number of model points to sample and cache.
        clean: remove duplicate/degenerate elements and close small holes (pymeshlab).
        symmetry: {"discrete": [[16 floats, translation in metres]], "continuous":
            [{"axis": [3], "offset": [3] metres}]} in the model frame of the file (after
            the unit scale); None for an asymmetric class. Must be given with
            recentre=False (a recentred mesh would move the symmetries' origin).
        recentre: move the origin to the bounding-box centre; False keeps the file's
            model frame (BOP models, whose poses refer to that frame).
        builtin_ids_taken: an explicit `class_id` must differ from the built-ins' ids too;
            False checks it against INTO only (ids need be unique only within a scene,
            which scene validation checks).
        source_note: the metadata's `source` text; default "imported from FILE".

    Returns:
        Path of the metadata file INTO/NAME.yaml.

    Raises:
        MeshFileNotFoundError: `path` does not exist (a FileNotFoundError).
        MeshInputError: the file cannot become an asset (module doc, "Bad inputs"; a ValueError).
        ValueError: bad name, taken name or id, unknown units.
    """
    _check_args(name, decimate, class_id, points)
    path = check_source(Path(path))
    unit_scale(units, path)
    into = Path(into)
    taken, builtins = _classes_beside(into)
    _check_name_free(name, into, taken, builtins)
    if symmetry is not None and recentre:
        raise ValueError(f"{path}: symmetries were given with recentre=True (expected recentre=False)")
    id_scope = [*builtins.values(), *taken.values()] if builtin_ids_taken or class_id is None else [*taken.values()]
    cid = _choose_class_id(class_id, id_scope)

    mesh, source = read_mesh_and_units(path, units)
    mesh = _repaired(mesh, path, source, clean, decimate, recentre)
    diameter = mesh_diameter(mesh.vertices)
    check_tabletop(diameter, path, source)
    bbox_min, bbox_size = bounding_box(mesh.vertices)
    check_surface(mesh, path)  # decimation can flatten a mesh too
    check_closed(mesh, path, name)
    model_points = sample_model_points(mesh, points)

    fields = {
        "name": name,
        "display_name": name.replace("_", " "),
        "class_id": cid,
        "mesh": f"{name}/mesh.ply",
        "units": source.label,
        "diameter": float(diameter),
        "bbox": {"min": [float(x) for x in bbox_min], "size": [float(x) for x in bbox_size]},
        "symmetry": symmetry or {"discrete": [], "continuous": []},
        "mirror_symmetric": False,
        "source": _source_note(source_note, path, source),
        "licence": "as the source file (user-provided)",
    }
    return _write_atomically(into, name, mesh, model_points, fields)


def _repaired(
    mesh: AssetMesh, path: Path, source: SourceUnits, clean: bool, decimate: int | None, recentre: bool
) -> AssetMesh:
    """The read mesh checked (some surface, a tabletop size), cleaned, decimated and recentred, as asked."""
    check_surface(mesh, path)
    check_tabletop(mesh_diameter(mesh.vertices), path, source)  # fail fast, before cleaning
    if clean:
        mesh = clean_mesh(mesh, path)
    if decimate is not None:
        mesh = decimate_mesh(mesh, decimate, path)
    if recentre:
        centre = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2.0
        mesh = mesh.transformed(offset=-centre)
    return mesh


def _source_note(note: str | None, path: Path, source: SourceUnits) -> str:
    """The metadata's `source`: `note` or "imported from FILE", plus a USD stage's unusual metersPerUnit."""
    if note is None:
        note = f"imported from {path.name}"
    if source.stage_mpu is not None and source.stage_mpu != UNITS_TO_METRES[source.label]:
        note += f" (stage metersPerUnit {source.stage_mpu:g})"
    return note


def _classes_beside(into: Path) -> tuple[dict[str, tuple[int | None, Path]], dict[str, tuple[int | None, Path]]]:
    """known_classes of INTO, and of the built-in folder (empty when INTO is that folder)."""
    taken = known_classes(into)
    builtin = builtin_meta_dir()
    builtins = known_classes(builtin) if builtin.resolve() != into.resolve() else {}
    return taken, builtins


def _check_name_free(
    name: str, into: Path, taken: dict[str, tuple[int | None, Path]], builtins: dict[str, tuple[int | None, Path]]
) -> None:
    """Refuse a class name already in INTO (a metadata file or a NAME/ folder) or among the built-ins."""
    if name in taken or (into / name).exists():
        where = taken[name][1] if name in taken else into / name
        raise ValueError(f"--name {name!r}: class already exists in {where} (choose another name or delete it)")
    if name in builtins:
        raise ValueError(f"--name {name!r}: a built-in class has this name ({builtins[name][1]}); choose another name")


def known_classes(folder: Path) -> dict[str, tuple[int | None, Path]]:
    """name -> (class_id, file) for every *.yaml in `folder`; tolerant of broken files."""
    import yaml

    found: dict[str, tuple[int | None, Path]] = {}
    if not folder.is_dir():
        return found
    for meta_path in sorted(folder.glob("*.yaml")):
        try:
            meta = yaml.safe_load(meta_path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            log.warning("%s: unreadable (%s); counting its file name as a taken class name", meta_path, exc)
            meta = None
        meta = meta if isinstance(meta, dict) else {}
        name = meta.get("name") if isinstance(meta.get("name"), str) else meta_path.stem
        cid = meta.get("class_id")
        found[name] = (cid if isinstance(cid, int) and not isinstance(cid, bool) else None, meta_path)
        found.setdefault(meta_path.stem, found[name])
    return found


def _check_args(name: str, decimate: int | None, class_id: int | None, points: int) -> None:
    """Refuse a bad --name, --decimate, --class-id or --points before any file is read."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(
            f"--name {name!r}: a class name must be lower-case letters, digits and '_' only (e.g. 'my_mug')"
        )
    if decimate is not None and (isinstance(decimate, bool) or not isinstance(decimate, int) or decimate < 4):
        raise ValueError(f"--decimate {decimate!r}: expected a face count >= 4, or none")
    if class_id is not None and (isinstance(class_id, bool) or not isinstance(class_id, int) or class_id < 1):
        raise ValueError(f"--class-id {class_id!r}: expected a positive integer, or none for the next free id >= 1000")
    if isinstance(points, bool) or not isinstance(points, int) or points < 1:
        raise ValueError(f"--points {points!r}: expected a positive number of model points")


def _choose_class_id(class_id: int | None, taken: list[tuple[int | None, Path]]) -> int:
    """`class_id` if free, else (when None) the smallest unused id >= 1000."""
    used = {cid: p for cid, p in taken if cid is not None}
    if class_id is None:
        cid = _FIRST_USER_CLASS_ID
        while cid in used:
            cid += 1
        return cid
    if class_id in used:
        free = _FIRST_USER_CLASS_ID
        while free in used:
            free += 1
        raise ValueError(
            f"--class-id {class_id}: already used by {used[class_id]} (pick another, e.g. {free}, or leave it out)"
        )
    return class_id


def _write_atomically(into: Path, name: str, mesh: AssetMesh, model_points: np.ndarray, fields: dict[str, Any]) -> Path:
    """Build NAME/ and NAME.yaml in a temp folder inside INTO, then rename them in.

    The temp folder is named by synthgen.core.files.temp_path (unique per process and
    call); the files in it are written and fsynced by core.files before the renames, and
    INTO is fsynced after each rename.
    """
    created_into = not into.exists()
    into.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(into / name)
    tmp.mkdir()
    folder, meta = into / name, into / f"{name}.yaml"
    moved = False
    try:
        save_asset_mesh(tmp / name, mesh)
        with atomic_open(tmp / name / f"model_points_{len(model_points)}.npy", "wb") as fh:
            np.save(fh, model_points)
        write_metadata(tmp / f"{name}.yaml", fields)
        os.rename(tmp / name, folder)  # fails rather than merging if NAME/ appeared meanwhile
        moved = True
        fsync_dir(into)
        if meta.exists():
            raise FileExistsError(f"{meta}: appeared during the import (another import of {name!r}?)")
        os.replace(tmp / f"{name}.yaml", meta)
        fsync_dir(into)
    except BaseException:
        if moved:
            shutil.rmtree(folder, ignore_errors=True)
        shutil.rmtree(tmp, ignore_errors=True)
        if created_into:
            try:
                into.rmdir()  # only if still empty: never remove what others put there
            except OSError:
                pass
        raise
    shutil.rmtree(tmp, ignore_errors=True)
    log.info("%s -> class %r (id %d): %s", fields["source"], name, fields["class_id"], meta)
    return meta
