"""The `manifest` check: DIR/dataset.json, its recorded config and the shards it lists.

See synthgen.inspect.qa's module docstring for what each check tests.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from synthgen.dataset.manifest import FORMAT, FORMAT_VERSION, SHARD_GLOB, manifest_path, read_manifest, shard_relpath
from synthgen.inspect.checks.report import CheckReport
from synthgen.scene.config import SceneConfig, config_from_record, config_hash, recorded_config

__all__ = ["check_recorded_config", "check_stray_shards", "open_manifest", "rebuilt_config_hash"]

_FIELDS = ("format", "format_version", "config", "config_hash", "shards", "state")


def open_manifest(root: Path, report: CheckReport, has_manifest: bool) -> dict[str, Any] | None:
    """DIR/dataset.json, checked; for a folder without one that holds shard-*.tar (a
    bop-webdataset from elsewhere), a stand-in listing those shards with no records, and
    manifest and checksum marked not applicable.

    Returns:
        The manifest, or None when there is none to check against (reported).
    """
    globbed = sorted(root.glob(SHARD_GLOB)) + sorted(root.glob(f"*/{SHARD_GLOB}"))
    if not has_manifest and globbed:
        report.skip("manifest", f"no {manifest_path(root).name}: shards found by globbing {SHARD_GLOB}")
        report.skip("checksum", f"no {manifest_path(root).name} records sizes and sha256")
        return {"shards": {g.relative_to(root).as_posix(): None for g in globbed}}
    return _load_manifest(root, report)


def _load_manifest(root: Path, report: CheckReport) -> dict[str, Any] | None:
    """DIR/dataset.json when it parses, has the format fields and this format version."""
    try:
        manifest = read_manifest(root)
    except (FileNotFoundError, ValueError) as exc:  # missing, not JSON, not an object: the message names the file
        report.add("manifest", str(exc))
        return None
    missing = [k for k in _FIELDS if k not in manifest]
    if missing:
        report.add("manifest", f"{manifest_path(root)}: missing field(s) {missing}")
        return None
    if manifest["format"] != FORMAT:
        report.add("manifest", f"format is {manifest['format']!r} (expected {FORMAT!r})")
        return None
    if not isinstance(manifest["format_version"], int) or manifest["format_version"] > FORMAT_VERSION:
        report.add(
            "manifest",
            f"format_version {manifest['format_version']!r} (this synthgen reads up to {FORMAT_VERSION}; upgrade it)",
        )
        return None
    if not isinstance(manifest["shards"], dict):
        report.add("manifest", f"shards: expected a mapping of shard path -> record, got {manifest['shards']!r}")
        return None
    state = manifest["state"]
    if state != "complete":
        report.add("manifest", f"state is {state!r}: incomplete: rerun synthgen render to finish")
    return manifest


def rebuilt_config_hash(config: SceneConfig, recorded: dict[str, Any]) -> str:
    """scene.config.config_hash of a rebuilt config, without the sections the manifest predates.

    Args:
        config: the SceneConfig rebuilt from `recorded` (scene.config.config_from_record).
        recorded: the manifest's "config".
    """
    if "exposure" in recorded:
        return config_hash(config)
    data = recorded_config(config)
    del data["exposure"]
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def check_recorded_config(manifest: dict[str, Any], report: CheckReport) -> SceneConfig | None:
    """The recorded config rebuilds into a SceneConfig whose hash is the recorded config_hash,
    and the manifest lists the shards that config plans (all of them when complete).

    Returns:
        The rebuilt config, or None when it does not rebuild (reported).
    """
    try:
        config = config_from_record(manifest["config"])
    except (ValueError, TypeError) as exc:
        report.add("manifest", f"{exc}; only checksum and key_to_shard were checked")
        return None
    raw = hashlib.sha256(json.dumps(manifest["config"], sort_keys=True).encode()).hexdigest()
    if raw != manifest["config_hash"]:
        report.add(
            "manifest",
            f"config_hash {str(manifest['config_hash'])[:12]} is not the hash of the recorded "
            f"config ({raw[:12]}): dataset.json was edited",
        )
    elif rebuilt_config_hash(config, manifest["config"]) != raw:
        report.add("manifest", "the recorded config does not rebuild into the same SceneConfig (hash differs)")
    _check_planned_shards(config, manifest, report)
    return config


def _check_planned_shards(config: SceneConfig, manifest: dict[str, Any], report: CheckReport) -> None:
    """The listed shards are the ones the config plans; a complete manifest lists every one."""
    from synthgen.dataset.pipeline import plan_shards

    out = config.output
    planned = [shard_relpath(t.split, t.name) for t in plan_shards(out.images, out.shard_size, out.splits)]
    unplanned = sorted(set(manifest["shards"]) - set(planned))
    if unplanned:
        report.add("manifest", f"shards {unplanned} are listed but not planned by the config ({len(planned)} shards)")
    if manifest["state"] == "complete":
        absent = [p for p in planned if p not in manifest["shards"]]
        if absent:
            report.add(
                "manifest",
                f"state is 'complete' but planned shards {absent} are not listed; rerun synthgen render to finish",
            )


def check_stray_shards(root: Path, manifest: dict[str, Any], report: CheckReport) -> None:
    """No shard-*.tar under DIR is missing from dataset.json."""
    listed = {Path(rel).as_posix() for rel in manifest["shards"]}
    for stray in sorted(root.rglob("shard-*.tar")):
        rel = stray.relative_to(root).as_posix()
        if rel not in listed:
            report.add("manifest", f"{stray}: on disk but not listed in dataset.json (a foreign or stale shard?)", rel)
