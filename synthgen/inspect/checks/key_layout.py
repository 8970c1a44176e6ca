"""The `key_to_shard` check across shards: each key is in one shard, the one that
DIR[/split]/key_to_shard.json names.

The per-shard half (a shard holds the keys its record lists) is in checks.shards.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from synthgen.dataset.manifest import key_to_shard_path, read_key_to_shard
from synthgen.inspect.checks.report import CheckReport

__all__ = ["KeyLocations", "check_key_to_shard", "check_unique_keys"]


@dataclass
class KeyLocations:
    """Where the shards put their keys, gathered while the shards are read.

    Attributes:
        found: key -> [(split, shard index, shard path)] of every shard it was found in.
        unknown: split -> indices of its shards that are missing or unreadable (their keys
            cannot be verified).
        splits: split -> shard index -> shard path, of every listed shard.
    """

    found: dict[str, list[tuple[str, int | None, str]]] = field(default_factory=dict)
    unknown: dict[str, set[int | None]] = field(default_factory=dict)
    splits: dict[str, dict[int | None, str]] = field(default_factory=dict)

    def in_split(self, split: str) -> dict[str, list[tuple[int | None, str]]]:
        """key -> [(shard index, shard path)] of the split's shards that hold it."""
        out: dict[str, list[tuple[int | None, str]]] = {}
        for key, where in self.found.items():
            for s, index, rel in where:
                if s == split:
                    out.setdefault(key, []).append((index, rel))
        return out


def check_unique_keys(locations: KeyLocations, report: CheckReport) -> None:
    """No key is in two shards (of any split); each copy is reported in its shard."""
    for key, where in sorted(locations.found.items()):
        if len(where) > 1:
            for _, _, rel in where:
                others = [r for _, _, r in where if r != rel]
                report.add("key_to_shard", f"key is also in {', '.join(others)} (a key must be in one shard)", rel, key)


def check_key_to_shard(root: Path, split: str, locations: KeyLocations, report: CheckReport) -> None:
    """DIR[/split]/key_to_shard.json against the keys actually found in the split's shards."""
    path = key_to_shard_path(root, split)
    try:
        mapping = read_key_to_shard(root, split)
    except FileNotFoundError:
        report.add("key_to_shard", f"{path}: missing")
        return
    except (ValueError, UnicodeDecodeError, OSError) as exc:
        report.add("key_to_shard", f"{path}: not valid JSON ({exc})")
        return
    if not isinstance(mapping, dict):
        report.add("key_to_shard", f"{path}: expected a JSON object key -> shard index, got {type(mapping).__name__}")
        return
    found = locations.in_split(split)
    label = path.relative_to(root).as_posix()
    for key, places in sorted(found.items()):
        for index, rel in places:
            if key not in mapping:
                report.add("key_to_shard", f"in the shard but missing from {label}", rel, key)
            elif mapping[key] != index and len(places) == 1:
                report.add(
                    "key_to_shard", f"{label} maps it to shard {mapping[key]!r}, it is in shard {index}", rel, key
                )
    shards, unreadable = locations.splits[split], locations.unknown.get(split, set())
    for key, index in sorted(mapping.items()):
        if key in found:
            continue
        if index in unreadable:
            continue  # that shard is missing or unreadable: already reported
        rel = shards.get(index) if isinstance(index, int) else None
        if rel is None:
            report.add("key_to_shard", f"{label} maps it to shard {index!r}, which dataset.json does not list", key=key)
        else:
            report.add("key_to_shard", f"{label} maps it to this shard, but the shard does not hold it", rel, key)
