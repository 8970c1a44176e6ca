"""Everything about a dataset's manifest: dataset.json, key_to_shard.json, shard names, the catalogue.

A dataset folder (docs/architecture.md, "Dataset on disk") holds

    DIR/dataset.json                  the manifest: FORMAT, FORMAT_VERSION, the resolved
                                      config and its hash, the classes, and one record per
                                      finished shard {"name", "samples", "bytes", "sha256",
                                      "shard_index", "split", "keys"} keyed by its path
                                      relative to DIR ("shard-000000.tar", "train/shard-000001.tar")
    DIR[/SPLIT]/shard-NNNNNN.tar      the shards; NNNNNN counts the split's shards from 0
    DIR[/SPLIT]/key_to_shard.json     {sample key: NNNNNN of the shard holding it}
    DIR/models/models_info.json       BOP models (synthgen.dataset.bop_io)

The two JSON files are written atomically (synthgen.core.files.write_json_atomic: indent 1,
sorted keys), so a reader sees a whole old or a whole new file. Readers and writers of
these files go through this module; a folder without dataset.json (a bop-webdataset from
elsewhere) is globbed for shard-*.tar, its subfolders taken as splits.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from synthgen.core.files import write_json_atomic
from synthgen.scene.config import SceneConfig, config_hash, recorded_config, software_versions

if TYPE_CHECKING:
    from synthgen.dataset.shards import ShardRecord

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "KEY_TO_SHARD_NAME",
    "MANIFEST_NAME",
    "SHARD_GLOB",
    "ShardEntry",
    "dataset_shards",
    "instance_class_names",
    "key_to_shard_path",
    "load_manifest",
    "load_models_info",
    "manifest_path",
    "new_manifest",
    "read_key_to_shard",
    "read_manifest",
    "scene_manifest",
    "shard_index",
    "shard_name",
    "shard_record",
    "shard_relpath",
    "write_key_to_shard",
    "write_manifest",
]

FORMAT = "synthgen-bop-webdataset"
# The newest dataset layout this synthgen writes (and the newest it reads); readers read every older one.
#   1: the first layout; KEY.mask.json and KEY.mask_visib.json are bare lists [RLE, ...] in gt.json order.
#   2: the mask files are BOP's {"0": RLE, "1": RLE, ...}, keyed by the instance's index in gt.json
#      (bop_toolkit's bop_imagewise.save_masks / io_load_masks, so its bop-webdataset reader reads them).
# A dataset keeps the version it was started with: resuming a version 1 dataset adds version 2 shards,
# which every reader reads alike (synthgen.dataset.bop_io.rles_from_bop takes both mask forms).
FORMAT_VERSION = 2
MANIFEST_NAME = "dataset.json"
KEY_TO_SHARD_NAME = "key_to_shard.json"
SHARD_GLOB = "shard-*.tar"
_SHARD_RE = re.compile(r"^shard-(\d+)\.tar$")


# ----------------------------------------------------------------------------- shard names


def shard_name(index: int) -> str:
    """File name of a split's shard number `index` (0-based): "shard-000003.tar"."""
    return f"shard-{int(index):06d}.tar"


def shard_index(name: str) -> int | None:
    """The NNNNNN of "shard-NNNNNN.tar" (or of a path ending in it), None for any other name."""
    match = _SHARD_RE.match(name.rpartition("/")[2])
    return int(match.group(1)) if match else None


def shard_relpath(split: str, name: str) -> str:
    """A shard's path relative to the dataset folder, the key of its manifest record: "SPLIT/NAME" or "NAME"."""
    return f"{split}/{name}" if split else name


def shard_record(record: ShardRecord, index: int, split: str, keys: Sequence[str]) -> dict[str, Any]:
    """The manifest record of a finished shard.

    Args:
        record: the ShardRecord its synthgen.dataset.shards.ShardWriter returned.
        index: the global shard index, recorded as "shard_index" (a render: the seeds' shard
            number; an import: the shard's position).
        split: the split ("" for none).
        keys: the sample keys in the shard, in file order.

    Returns:
        {"name", "samples", "bytes", "sha256", "shard_index", "split", "keys"}.
    """
    return {**dataclasses.asdict(record), "shard_index": index, "split": split, "keys": list(keys)}


# ----------------------------------------------------------------------------- dataset.json


def manifest_path(dataset_dir: str | Path) -> Path:
    """DIR/dataset.json."""
    return Path(dataset_dir) / MANIFEST_NAME


def new_manifest(fields: Mapping[str, Any]) -> dict[str, Any]:
    """A manifest of this format and FORMAT_VERSION holding `fields` (config, shards, state, ...)."""
    return {"format": FORMAT, "format_version": FORMAT_VERSION, **fields}


def scene_manifest(config: SceneConfig, shards: Mapping[str, Any], state: str, **extra: Any) -> dict[str, Any]:
    """The manifest of a dataset rendered from `config`: `synthgen render`'s and the online cache's.

    Args:
        config: the resolved scene config; recorded with its config_hash, seed, software versions,
            classes and image count (synthgen.scene.config.recorded_config).
        shards: shard name -> record (shard_record). state: "running" or "complete".
        extra: further fields, after those (the online cache's "online").
    """
    fields = {
        "config": recorded_config(config),
        "config_hash": config_hash(config),
        "seed": config.seed,
        "versions": software_versions(config.render.renderer),
        "classes": list(config.objects.classes),
        "images": config.output.images,
        "shards": dict(shards),
        "state": state,
        **extra,
    }
    return new_manifest(fields)


def read_manifest(dataset_dir: str | Path) -> dict[str, Any]:
    """DIR/dataset.json as a dict (its fields are not checked here; synthgen.qa.check_dataset does).

    Raises:
        FileNotFoundError: naming the file, when the folder has none.
        ValueError: naming the file, when it is not valid JSON or not a JSON object.
    """
    path = manifest_path(dataset_dir)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (expected a dataset folder written by synthgen render)")
    try:
        manifest = json.loads(path.read_text())
    except (ValueError, OSError) as exc:  # UnicodeDecodeError is a ValueError
        raise ValueError(f"{path}: not valid JSON ({exc}); rerun synthgen render into a new folder") from exc
    if not isinstance(manifest, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(manifest).__name__}")
    return manifest


def write_manifest(dataset_dir: str | Path, manifest: Mapping[str, Any]) -> Path:
    """Write DIR/dataset.json atomically (indent 1, sorted keys); returns its path."""
    path = manifest_path(dataset_dir)
    write_json_atomic(path, manifest)
    return path


def load_manifest(dataset_dir: str | Path) -> dict[str, Any]:
    """DIR/dataset.json as a dict, or {} for a dataset without one (see `read_manifest`)."""
    return read_manifest(dataset_dir) if manifest_path(dataset_dir).exists() else {}


# ----------------------------------------------------------------------------- key_to_shard.json


def key_to_shard_path(dataset_dir: str | Path, split: str = "") -> Path:
    """DIR/SPLIT/key_to_shard.json, or DIR/key_to_shard.json for an unsplit dataset."""
    root = Path(dataset_dir)
    return (root / split if split else root) / KEY_TO_SHARD_NAME


def write_key_to_shard(dataset_dir: str | Path, split: str, shards: Mapping[str, Mapping[str, Any]]) -> Path:
    """Write the split's key_to_shard.json from the manifest's shard records; returns its path.

    Args:
        dataset_dir: the dataset folder.
        split: the split ("" for none); records of other splits are skipped.
        shards: the manifest's "shards", {relative path: record with "split" and "keys"}.

    Every key of a record maps to the NNNNNN of its shard's file name (`shard_index`).
    """
    mapping: dict[str, int] = {}
    for rel, record in sorted(shards.items()):
        if record["split"] == split:
            index = shard_index(rel)
            if index is None:
                raise ValueError(f"{manifest_path(dataset_dir)}: shard {rel!r} is not named shard-NNNNNN.tar")
            mapping.update(dict.fromkeys(record["keys"], index))
    path = key_to_shard_path(dataset_dir, split)
    write_json_atomic(path, mapping)
    return path


def read_key_to_shard(dataset_dir: str | Path, split: str = "") -> Any:
    """The parsed key_to_shard.json of a split (normally {key: shard index}; the caller checks the type).

    Raises:
        FileNotFoundError: the split has none.
        ValueError: not valid JSON (json.JSONDecodeError, UnicodeDecodeError).
    """
    return json.loads(key_to_shard_path(dataset_dir, split).read_text())


# ----------------------------------------------------------------------------- catalogue


@dataclass(frozen=True)
class ShardEntry:
    """One shard of a dataset: its file, split ("" for none), global index, sample keys (None: unknown)."""

    path: Path
    split: str
    index: int
    keys: tuple[str, ...] | None


def dataset_shards(dataset_dir: str | Path, split: str | None = None) -> list[ShardEntry]:
    """The shards of a dataset in shard order (global shard index), optionally of one split.

    Reads DIR/dataset.json (written by `synthgen render`); a folder without one (a BOP
    dataset from elsewhere) is globbed for shard-*.tar, its subfolders taken as splits.

    Raises:
        FileNotFoundError: the folder has neither a manifest nor shards.
        ValueError: `split` is not one of the dataset's splits (the message lists them),
            or dataset.json is not a JSON object.
    """
    root = Path(dataset_dir)
    if manifest_path(root).exists():
        manifest = read_manifest(root)
        entries = [
            ShardEntry(root / rel, str(rec.get("split", "")), int(rec.get("shard_index", i)), tuple(rec["keys"]))
            for i, (rel, rec) in enumerate(manifest.get("shards", {}).items())
        ]
    else:
        paths = sorted(root.glob(SHARD_GLOB)) + sorted(root.glob(f"*/{SHARD_GLOB}"))
        if not paths:
            raise FileNotFoundError(
                f"{root}: no {MANIFEST_NAME} and no {SHARD_GLOB}; point at a folder written by `synthgen render`"
            )
        entries = [ShardEntry(p, "" if p.parent == root else p.parent.name, i, None) for i, p in enumerate(paths)]
    entries.sort(key=lambda e: e.index)
    if split is not None:
        splits = sorted({e.split for e in entries})
        if split not in splits:
            raise ValueError(f"{root}: split {split!r} not found (the dataset has {splits or 'no shards'})")
        entries = [e for e in entries if e.split == split]
    return entries


def load_models_info(dataset_dir: str | Path) -> dict[int, dict[str, Any]]:
    """DIR/models/models_info.json keyed by int obj_id, values as on disk (BOP, millimetres).

    Raises:
        FileNotFoundError: naming the file, when the dataset has no models folder.
    """
    path = Path(dataset_dir) / "models" / "models_info.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing; the dataset needs its BOP models folder to draw 3D boxes")
    return {int(k): v for k, v in json.loads(path.read_text()).items()}


def instance_class_names(obj_ids: Sequence[int], synthgen_json: dict[str, Any] | None) -> list[str]:
    """Class name per instance: from KEY.synthgen.json, else BOP's "obj_000001" style."""
    names = (synthgen_json or {}).get("class_names")
    if isinstance(names, list) and len(names) == len(obj_ids):
        return [str(n) for n in names]
    return [f"obj_{int(i):06d}" for i in obj_ids]
