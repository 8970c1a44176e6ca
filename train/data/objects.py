"""The object classes a network is trained on: BOP models folder -> model points, diameters, symmetries.

A dataset written by ``synthgen render`` carries its models (DIR/models: obj_XXXXXX.ply in
millimetres and models_info.json, BOP layout); a plain BOP models folder works the same. Every
quantity here is in metres (docs/architecture.md, "Conventions"); the mm -> m step is synthgen.dataset.bop_io's.

The network's class index k (0..C-1) is the position of the BOP obj_id in ``ObjectSet.obj_ids``
(sorted), so a run stores its obj_ids and evaluation maps them back the same way.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from synthgen.dataset import bop_io

__all__ = [
    "ObjectClass",
    "ObjectSet",
    "dataset_class_names",
    "load_object_set",
    "rotations_with_identity",
    "symmetry_transforms",
]

CONTINUOUS_SYMMETRY_STEPS = 36  # discretisation of a continuous symmetry (10 degrees) for 2D-Proj


@dataclass(frozen=True)
class ObjectClass:
    """One class: BOP id, name, and model-frame geometry in metres.

    Attributes:
        obj_id: BOP object id (>= 1).
        name: class name, as the dataset names it (`dataset_class_names`), else "obj_000001".
        diameter: metres (models_info "diameter" / 1000).
        symmetric: True when models_info lists any symmetry: ADD-S and the symmetric loss apply.
        points: (M, 3) float32 Poisson-disk surface points, metres (synthgen.assets.measure.sample_model_points).
        box_corners: (8, 3) float32 corners of the model's bounding box, metres.
        symmetries: (S, 4, 4) float64 model-frame symmetry transforms (translation in metres),
            not including the identity; continuous ones discretised.
    """

    obj_id: int
    name: str
    diameter: float
    symmetric: bool
    points: np.ndarray
    box_corners: np.ndarray
    symmetries: np.ndarray


@dataclass(frozen=True)
class ObjectSet:
    """The classes of a run, ordered by obj_id; index k is the network's class k."""

    classes: tuple[ObjectClass, ...]

    @property
    def obj_ids(self) -> list[int]:
        return [c.obj_id for c in self.classes]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.classes]

    def __len__(self) -> int:
        return len(self.classes)

    def index_of(self, obj_id: int) -> int:
        """Class index of a BOP obj_id.

        Raises:
            KeyError: an id the run was not built for, naming the known ids.
        """
        for k, c in enumerate(self.classes):
            if c.obj_id == obj_id:
                return k
        raise KeyError(f"obj_id {obj_id} is not one of this run's classes {self.obj_ids}")

    def lookup_table(self) -> np.ndarray:
        """(max_id + 1,) int64 obj_id -> class index, -1 for unknown ids (0 is padding)."""
        table = np.full(max(self.obj_ids) + 1, -1, np.int64)
        for k, c in enumerate(self.classes):
            table[c.obj_id] = k
        return table


def symmetry_transforms(info: dict, steps: int = CONTINUOUS_SYMMETRY_STEPS) -> np.ndarray:
    """(S, 4, 4) model-frame symmetries of a models_info entry (BOP, mm) with translations in metres.

    Discrete ones as listed; each continuous one (axis, offset) as `steps` - 1 rotations about
    the axis through the offset. The identity is not included.
    """
    out = []
    for flat in info.get("symmetries_discrete", []) or []:
        T = np.asarray(flat, np.float64).reshape(4, 4).copy()
        T[:3, 3] /= bop_io.MM_PER_M
        out.append(T)
    for sym in info.get("symmetries_continuous", []) or []:
        axis = np.asarray(sym["axis"], np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(sym.get("offset", [0, 0, 0]), np.float64) / bop_io.MM_PER_M
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        for i in range(1, steps):
            angle = 2 * np.pi * i / steps
            R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = offset - R @ offset
            out.append(T)
    return np.stack(out) if out else np.zeros((0, 4, 4))


_OBJ_NAME_RE = re.compile(r"^obj_(\d{6})$")


def dataset_class_names(dataset_dir: str | Path, obj_ids: Sequence[int] = ()) -> dict[int, str]:
    """obj_id -> class name, as a dataset names its classes (never by this machine's ids).

    Read from DIR/dataset.json "classes": entries {"name": ..., "obj_id": ...} (also
    "class_id" or "id") and "obj_XXXXXX" strings carry their ids. Plain names without ids
    (what `synthgen render` writes) are paired with ids only when that is unambiguous: one
    name and one obj_id in `obj_ids`, or else the name's class in the asset registry (the
    built-ins and the manifest's config.objects.asset_dirs), looked up by name, when those
    ids are exactly `obj_ids`. Ids not named here are left out (the caller names them
    obj_XXXXXX).

    Args:
        dataset_dir: the dataset folder (a missing or unreadable dataset.json gives {}).
        obj_ids: the ids of the dataset's models folder, for the plain-name pairing.
    """
    path = Path(dataset_dir) / "dataset.json"
    try:
        manifest = json.loads(path.read_text())
        classes = manifest.get("classes", [])
    except (OSError, ValueError, AttributeError):
        return {}
    if not isinstance(classes, list):
        return {}
    names: dict[int, str] = {}
    plain: list[str] = []
    for entry in classes:
        if isinstance(entry, dict):
            cid = next((entry[k] for k in ("obj_id", "class_id", "id") if k in entry), None)
            if isinstance(entry.get("name"), str) and isinstance(cid, int) and not isinstance(cid, bool):
                names[cid] = entry["name"]
        elif isinstance(entry, str):
            match = _OBJ_NAME_RE.match(entry)
            if match:
                names[int(match.group(1))] = entry
            else:
                plain.append(entry)
    ids = sorted({int(i) for i in obj_ids} - set(names))
    if plain and len(plain) == len(ids) == 1:
        names[ids[0]] = plain[0]
    elif plain and len(plain) == len(ids):
        try:
            from synthgen.assets.registry import load_registry

            dirs = ((manifest.get("config") or {}).get("objects") or {}).get("asset_dirs") or []
            registry = load_registry([d for d in dirs if isinstance(d, str) and Path(d).is_dir()])
            by_name = {registry.get(n).class_id: n for n in plain}
        except (KeyError, ValueError, OSError, AttributeError):
            by_name = {}
        if sorted(by_name) == ids:
            names.update(by_name)
    return names


def load_object_set(
    models_dir: str | Path,
    obj_ids: Sequence[int] | None = None,
    n_points: int = 10_000,
    seed: int = 0,
    class_names: Mapping[int, str] | None = None,
) -> ObjectSet:
    """The classes of a BOP models folder.

    Args:
        models_dir: the folder holding models_info.json and obj_XXXXXX.ply (millimetres); for a
            dataset folder, DIR/models (train.run.run_folder.models_folder finds it).
        obj_ids: the classes to load (default: all in models_info.json), in any order; the
            set is ordered by obj_id.
        n_points: model points per class (the method uses M = 10,000).
        seed: seed of the surface sampling.
        class_names: obj_id -> name; default the dataset's own names
            (`dataset_class_names` of the folder holding `models_dir`), "obj_XXXXXX" for
            the rest.

    Raises:
        FileNotFoundError: no models_info.json or a missing PLY, naming the path.
        KeyError: an obj_id not in models_info.json, naming the file.
    """
    from synthgen.assets.measure import sample_model_points
    from synthgen.assets.mesh import read_ply
    from synthgen.dataset.bop_io import box_corners_model

    models_dir = Path(models_dir)
    info_path = models_dir / "models_info.json"
    if not info_path.exists():
        raise FileNotFoundError(
            f"{info_path}: missing; give a BOP models folder (DIR/models of a dataset written by `synthgen render`)"
        )
    infos = {int(k): v for k, v in json.loads(info_path.read_text()).items()}
    ids = sorted(infos) if obj_ids is None else sorted({int(i) for i in obj_ids})
    if class_names is None:
        class_names = dataset_class_names(models_dir.parent, sorted(infos))
    classes = []
    for obj_id in ids:
        if obj_id not in infos:
            raise KeyError(f"{info_path}: no entry for obj_id {obj_id} (has {sorted(infos)})")
        info = infos[obj_id]
        ply = models_dir / f"obj_{obj_id:06d}.ply"
        if not ply.exists():
            raise FileNotFoundError(f"{ply}: missing model for obj_id {obj_id} listed in {info_path}")
        mesh = read_ply(ply)
        mesh = dataclasses.replace(mesh, vertices=mesh.vertices / bop_io.MM_PER_M)
        points = sample_model_points(mesh, n_points, seed + obj_id)
        symmetries = symmetry_transforms(info)
        classes.append(
            ObjectClass(
                obj_id=obj_id,
                name=class_names.get(obj_id, f"obj_{obj_id:06d}"),
                diameter=float(info["diameter"]) / bop_io.MM_PER_M,
                symmetric=len(symmetries) > 0,
                points=points.astype(np.float32),
                box_corners=box_corners_model(info).astype(np.float32),
                symmetries=symmetries,
            )
        )
    if not classes:
        raise ValueError(f"{info_path}: no object classes")
    return ObjectSet(tuple(classes))


def rotations_with_identity(symmetries: np.ndarray) -> np.ndarray:
    """(1 + S, 3, 3): the identity, then the rotation parts of (S, 4, 4) model-frame symmetries."""
    listed = np.asarray(symmetries, np.float64).reshape(-1, 4, 4)[:, :3, :3]
    return np.concatenate([np.eye(3)[None], listed])
