"""The dataset catalogue: which shards a dataset has, its manifest, models_info and class names.

A dataset written by `synthgen render` lists its shards in DIR/dataset.json; a folder
without one (a bop-webdataset from elsewhere) is globbed for shard-*.tar, its
subfolders taken as splits.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["ShardEntry", "dataset_shards", "instance_class_names", "load_manifest", "load_models_info"]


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
        ValueError: `split` is not one of the dataset's splits (the message lists them).
    """
    root = Path(dataset_dir)
    manifest_path = root / "dataset.json"
    if manifest_path.exists():
        manifest = json.loads(manifest_path.read_text())
        entries = [
            ShardEntry(root / rel, str(rec.get("split", "")), int(rec.get("shard_index", i)), tuple(rec["keys"]))
            for i, (rel, rec) in enumerate(manifest.get("shards", {}).items())
        ]
    else:
        paths = sorted(root.glob("shard-*.tar")) + sorted(root.glob("*/shard-*.tar"))
        if not paths:
            raise FileNotFoundError(
                f"{root}: no dataset.json and no shard-*.tar; point at a folder written by `synthgen render`"
            )
        entries = [ShardEntry(p, "" if p.parent == root else p.parent.name, i, None) for i, p in enumerate(paths)]
    entries.sort(key=lambda e: e.index)
    if split is not None:
        splits = sorted({e.split for e in entries})
        if split not in splits:
            raise ValueError(f"{root}: split {split!r} not found (the dataset has {splits or 'no shards'})")
        entries = [e for e in entries if e.split == split]
    return entries


def load_manifest(dataset_dir: str | Path) -> dict[str, Any]:
    """DIR/dataset.json as a dict, or {} for a dataset without one."""
    path = Path(dataset_dir) / "dataset.json"
    return json.loads(path.read_text()) if path.exists() else {}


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
