"""Asset registry: assets_meta/*.yaml -> AssetInfo, meshes built or loaded and cached.

A metadata file describes one class (docs/architecture.md, "Assets"). Built-in classes
name a procedural `builder`; imported ones name a `mesh` file relative to the metadata
file. Procedural meshes are built once and cached under $SYNTHGEN_CACHE (default
~/.cache/synthgen), keyed by the builder's version and source, so every process reads
the same bytes. Every file is written with synthgen.core.files (temporary sibling,
fsync, rename).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from synthgen.assets.mesh import AssetMesh, load_asset_mesh, save_asset_mesh
from synthgen.core.files import atomic_open, write_text_atomic

__all__ = [
    "METADATA_KEYS",
    "AssetInfo",
    "AssetRegistry",
    "builtin_meta_dir",
    "cache_dir",
    "load_registry",
    "write_metadata",
]

METADATA_KEYS = (
    "name", "display_name", "class_id", "builder", "mesh", "units", "diameter", "bbox",
    "symmetry", "mirror_symmetric", "source", "licence",
)  # fmt: skip
UNITS_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001}


@dataclass(frozen=True)
class AssetInfo:
    """One object class, as its metadata file describes it. Lengths in metres.

    Attributes:
        symmetries_discrete: 4x4 model-frame transforms (row-major, translation in
            metres) that leave the object's appearance unchanged, as BOP models_info.
        symmetries_continuous: (axis, offset) pairs, offset in metres, as BOP.
    """

    name: str
    display_name: str
    class_id: int
    builder: str | None
    mesh_path: Path | None
    units: str
    diameter: float
    bbox_min: tuple[float, float, float]
    bbox_size: tuple[float, float, float]
    symmetries_discrete: tuple[tuple[float, ...], ...]
    symmetries_continuous: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...]
    mirror_symmetric: bool
    source: str
    licence: str
    meta_path: Path

    @property
    def is_symmetric(self) -> bool:
        """True when the class has any discrete or continuous symmetry (ADD-S applies)."""
        return bool(self.symmetries_discrete or self.symmetries_continuous)


def builtin_meta_dir() -> Path:
    """The repository's assets_meta/ folder (or $SYNTHGEN_ASSETS_META)."""
    env = os.environ.get("SYNTHGEN_ASSETS_META")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "assets_meta"


def cache_dir() -> Path:
    """Where built meshes and model points are cached ($SYNTHGEN_CACHE or ~/.cache/synthgen)."""
    env = os.environ.get("SYNTHGEN_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "synthgen"


def _require(meta: dict[str, Any], key: str, path: Path, kind: type | tuple[type, ...], form: str) -> Any:
    if key not in meta:
        raise ValueError(f"{path}: {key}: missing (expected {form})")
    value = meta[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ValueError(f"{path}: {key}: {value!r} (expected {form})")
    return value


def _vec3(value: Any, path: Path, key: str) -> tuple[float, float, float]:
    if not (isinstance(value, list | tuple) and len(value) == 3):
        raise ValueError(f"{path}: {key}: {value!r} (expected a list of 3 numbers)")
    return tuple(float(x) for x in value)  # type: ignore[return-value]


def parse_metadata(path: Path) -> AssetInfo:
    """Read and validate one metadata file.

    Raises:
        ValueError: naming the file, the field, the bad value and the expected form.
    """
    return _parse_metadata_text(path.read_text(), path)


def _parse_metadata_text(text: str, path: Path) -> AssetInfo:
    """Validate the text of metadata file `path` (relative mesh paths resolve against its folder)."""
    try:
        meta = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a mapping of metadata fields, got {type(meta).__name__}")
    unknown = sorted(set(meta) - set(METADATA_KEYS))
    if unknown:
        raise ValueError(f"{path}: unknown field(s) {unknown} (expected only {list(METADATA_KEYS)})")
    name = _require(meta, "name", path, str, "a class name such as 'die'")
    class_id = _require(meta, "class_id", path, int, "a positive integer")
    if class_id < 1:
        raise ValueError(f"{path}: class_id: {class_id} (expected a positive integer)")
    builder, mesh = meta.get("builder"), meta.get("mesh")
    if (builder is None) == (mesh is None):
        raise ValueError(f"{path}: exactly one of 'builder' and 'mesh' must be given")
    mesh_path = (path.parent / mesh).resolve() if mesh is not None else None
    units = meta.get("units", "m")
    if units not in UNITS_TO_METRES:
        raise ValueError(f"{path}: units: {units!r} (expected one of {list(UNITS_TO_METRES)})")
    diameter = _require(meta, "diameter", path, (int, float), "the diameter in metres")
    bbox = _require(meta, "bbox", path, dict, "{min: [x, y, z], size: [x, y, z]} in metres")
    sym = meta.get("symmetry") or {}
    if not isinstance(sym, dict) or set(sym) - {"discrete", "continuous"}:
        raise ValueError(f"{path}: symmetry: {sym!r} (expected {{discrete: [...], continuous: [...]}})")
    discrete = []
    for i, t in enumerate(sym.get("discrete") or []):
        arr = np.asarray(t, dtype=np.float64).reshape(-1)
        if arr.size != 16:
            raise ValueError(f"{path}: symmetry.discrete[{i}]: expected 16 numbers (4x4 row-major)")
        discrete.append(tuple(arr.tolist()))
    continuous = []
    for i, c in enumerate(sym.get("continuous") or []):
        if not isinstance(c, dict) or "axis" not in c:
            raise ValueError(
                f"{path}: symmetry.continuous[{i}]: {c!r} (expected {{axis: [x, y, z], offset: [x, y, z]}})"
            )
        continuous.append((_vec3(c["axis"], path, "axis"), _vec3(c.get("offset", [0, 0, 0]), path, "offset")))
    return AssetInfo(
        name=name,
        display_name=str(meta.get("display_name", name)),
        class_id=class_id,
        builder=builder,
        mesh_path=mesh_path,
        units=units,
        diameter=float(diameter),
        bbox_min=_vec3(bbox.get("min"), path, "bbox.min"),
        bbox_size=_vec3(bbox.get("size"), path, "bbox.size"),
        symmetries_discrete=tuple(discrete),
        symmetries_continuous=tuple(continuous),
        mirror_symmetric=bool(meta.get("mirror_symmetric", False)),
        source=str(meta.get("source", "")),
        licence=str(meta.get("licence", "")),
        meta_path=path,
    )


def write_metadata(path: str | Path, fields: dict[str, Any]) -> Path:
    """Write a metadata file atomically, in METADATA_KEYS order, after validating its text.

    Raises:
        ValueError: the fields do not make a valid metadata file (PATH is then unchanged).
    """
    path = Path(path)
    ordered = {k: fields[k] for k in METADATA_KEYS if k in fields}
    text = yaml.safe_dump(ordered, sort_keys=False, default_flow_style=None)
    _parse_metadata_text(text, path)
    write_text_atomic(path, text)
    return path


def _build_procedural(builder: str) -> AssetMesh:
    if builder == "die":
        from synthgen.assets.die import build_die

        return build_die()
    if builder.startswith("animal:"):
        from synthgen.assets.animals import build_animal

        return build_animal(builder.split(":", 1)[1])
    raise ValueError(f"unknown builder {builder!r} (expected 'die' or 'animal:NAME')")


def _builder_version(builder: str) -> str:
    """Cache key of a builder: its BUILDER_VERSION and a hash of its source (the animals'
    with synthgen.assets.meshlab's, which holds their decimation parameters), so an edited
    builder never serves a stale cached mesh."""
    import hashlib
    import importlib

    names = ["synthgen.assets.die"] if builder == "die" else ["synthgen.assets.animals", "synthgen.assets.meshlab"]
    modules = [importlib.import_module(n) for n in names]
    digest = hashlib.sha256(b"".join(Path(m.__file__).read_bytes() for m in modules)).hexdigest()[:12]
    return f"{modules[0].BUILDER_VERSION}-{digest}"


class AssetRegistry:
    """The classes a run may use, by name, with meshes and model points on demand.

    Names are unique; class ids need not be (a BOP dataset's imported objects keep BOP's
    ids, which may equal a built-in's). Ids must be unique only among the classes of one
    scene: `check_unique_ids`, called where a scene's class list is resolved.
    """

    def __init__(self, infos: list[AssetInfo]):
        self._by_name: dict[str, AssetInfo] = {}
        for info in infos:
            if info.name in self._by_name:
                first = self._by_name[info.name].meta_path
                raise ValueError(f"{info.meta_path}: class name {info.name!r} already defined in {first}")
            self._by_name[info.name] = info
        self._meshes: dict[str, AssetMesh] = {}

    def names(self) -> list[str]:
        """Class names ordered by class id (then name, where ids repeat)."""
        return [i.name for i in sorted(self._by_name.values(), key=lambda i: (i.class_id, i.name))]

    def check_unique_ids(self, names: list[str] | tuple[str, ...], source: str) -> None:
        """Refuse a class list in which two classes share a class_id.

        Args:
            names: the classes of one scene (each known to this registry).
            source: the scene file, quoted in the error.

        Raises:
            ValueError: naming `source`, the two classes (with their metadata files) and the id.
            KeyError: an unknown class name.
        """
        seen: dict[int, AssetInfo] = {}
        for name in names:
            info = self.get(name)
            first = seen.setdefault(info.class_id, info)
            if first is not info:
                raise ValueError(
                    f"{source}: objects.classes: {first.name!r} ({first.meta_path}) and {info.name!r} "
                    f"({info.meta_path}) share class_id {info.class_id} (expected unique ids within a scene: "
                    "drop one, or re-import one with another --class-id)"
                )

    def __iter__(self):
        return iter(self._by_name[n] for n in self.names())

    def __len__(self) -> int:
        return len(self._by_name)

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def get(self, name: str) -> AssetInfo:
        """The class called `name`; KeyError lists the known names."""
        if name not in self._by_name:
            raise KeyError(f"unknown object class {name!r} (known: {', '.join(self.names())})")
        return self._by_name[name]

    def mesh_folder(self, info: AssetInfo) -> Path:
        """Folder holding mesh.ply (and texture.png) of a class, built first if procedural."""
        if info.mesh_path is not None:
            if not info.mesh_path.exists():
                raise FileNotFoundError(
                    f"{info.meta_path}: mesh: {info.mesh_path} does not exist (re-run `synthgen assets import`)"
                )
            return info.mesh_path.parent
        folder = cache_dir() / "assets" / f"{info.name}-v{_builder_version(info.builder)}"
        if not (folder / "mesh.ply").exists():
            save_asset_mesh(folder, _build_procedural(info.builder))
        return folder

    def mesh(self, name: str) -> AssetMesh:
        """The class's mesh in metres (built or loaded once per process)."""
        if name not in self._meshes:
            info = self.get(name)
            folder = self.mesh_folder(info)
            ply = info.mesh_path if info.mesh_path is not None else folder / "mesh.ply"
            self._meshes[name] = load_asset_mesh(ply)
        return self._meshes[name]

    def model_points(self, name: str, count: int = 10_000) -> np.ndarray:
        """(count, 3) Poisson-disk surface points, metres, cached beside the mesh."""
        from synthgen.assets.measure import sample_model_points

        info = self.get(name)
        folder = self.mesh_folder(info)
        path = folder / f"model_points_{count}.npy"
        if path.exists():
            return np.load(path)
        points = sample_model_points(self.mesh(name), count)
        with atomic_open(path, "wb") as fh:
            np.save(fh, points)
        return points


def load_registry(extra_dirs: list[str | Path] | tuple[str | Path, ...] = ()) -> AssetRegistry:
    """Built-in classes from assets_meta/ plus every *.yaml in `extra_dirs`."""
    dirs = [builtin_meta_dir(), *[Path(d) for d in extra_dirs]]
    infos = []
    for d in dirs:
        if not d.is_dir():
            raise FileNotFoundError(f"asset metadata folder {d} does not exist")
        infos += [parse_metadata(p) for p in sorted(d.glob("*.yaml"))]
    return AssetRegistry(infos)
