"""The checks of one listed shard: its file (`manifest`, `checksum`), its size and sha256
(`checksum`), reading its samples (`decode`), and the keys and sample count its manifest
record lists (`key_to_shard`).

See synthgen.inspect.qa's module docstring for what each check tests.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from synthgen.dataset.manifest import shard_index
from synthgen.inspect.checks.key_layout import KeyLocations
from synthgen.inspect.checks.report import CheckReport

__all__ = ["SampleHandler", "check_checksum", "check_shard"]

SampleHandler = Callable[[str, str, dict[str, bytes]], None]  # (shard path, key, members) -> None


def check_shard(
    root: Path,
    rel: str,
    record: Any,
    has_manifest: bool,
    locations: KeyLocations,
    report: CheckReport,
    on_sample: SampleHandler,
) -> None:
    """One shard of the manifest: its name, file, checksum and record, and each of its samples
    handed to `on_sample` in shard order; where its keys are goes into `locations`.

    Args:
        root: the dataset folder.
        rel: the shard's path relative to root, as the manifest lists it.
        record: its manifest record (None for a shard found by globbing, without dataset.json).
        has_manifest: whether DIR/dataset.json exists (else the shards carry no records).
        locations: filled with the shard and the keys it holds.
        report: where failures go.
        on_sample: called with (rel, key, members) for every sample read.
    """
    from synthgen.dataset.shards import ShardError

    report.checked_shards += 1
    split, _, name = rel.rpartition("/")
    index = shard_index(name)
    if index is None:
        report.add("key_to_shard", f"shard name {name!r} is not shard-NNNNNN.tar", rel)
    locations.splits.setdefault(split, {})[index] = rel
    path = _shard_file(root, rel, report)
    if path is None:
        locations.unknown.setdefault(split, set()).add(index)
        return
    unrecorded = record is None and not has_manifest
    if not isinstance(record, dict):
        if not unrecorded:
            report.add("manifest", f"shard record is {type(record).__name__}, expected a mapping", rel)
        record = {}
    if not unrecorded:
        check_checksum(path, rel, record, report)
    try:
        keys = _read_samples(path, rel, split, index, locations, report, on_sample)
    except ShardError:
        locations.unknown.setdefault(split, set()).add(index)
        return
    _check_record_keys(rel, record, keys, unrecorded, report)


def _shard_file(root: Path, rel: str, report: CheckReport) -> Path | None:
    """The shard's file, or None when its path leaves the folder or it is missing (reported)."""
    if ".." in Path(rel).parts or Path(rel).is_absolute():
        report.add("manifest", f"shard path {rel!r} leaves the dataset folder", rel)
        return None
    path = root / rel
    if not path.is_file():
        report.add("checksum", f"{path}: missing (listed in dataset.json); rerun synthgen render", rel)
        return None
    return path


def check_checksum(path: Path, rel: str, record: dict[str, Any], report: CheckReport) -> None:
    """The shard has its manifest record's byte size and sha256."""
    from synthgen.dataset.shards import sha256_file

    size = path.stat().st_size
    if size != record.get("bytes"):
        report.add("checksum", f"{size} bytes, dataset.json says {record.get('bytes')}", rel)
    digest = sha256_file(path)
    if digest != record.get("sha256"):
        report.add(
            "checksum",
            f"sha256 {digest[:12]}.. != dataset.json {str(record.get('sha256'))[:12]}..; the shard changed after "
            "it was written (delete it and rerun synthgen render to re-make it)",
            rel,
        )


def _read_samples(
    path: Path,
    rel: str,
    split: str,
    index: int | None,
    locations: KeyLocations,
    report: CheckReport,
    on_sample: SampleHandler,
) -> list[str]:
    """The shard's keys, in order; each sample is counted, located and handed to on_sample.

    Raises:
        ShardError: the shard is corrupt or truncated (reported as `decode`).
    """
    keys: list[str] = []
    for key, members in _shard_samples(path, rel, report):
        keys.append(key)
        locations.found.setdefault(key, []).append((split, index, rel))
        report.total_samples += 1
        on_sample(rel, key, members)
    return keys


def _shard_samples(path: Path, rel: str, report: CheckReport) -> Iterator[tuple[str, dict[str, bytes]]]:
    """The samples of one shard. A bad sample (a link, an unsafe name, an oversize member: a
    SampleError) is a `decode` failure and left out; any other ShardError (a corrupt or
    truncated tar) ends the shard with a `decode` failure and is raised."""
    from synthgen.dataset.shards import SampleError, ShardError, iter_shard

    def bad_sample(exc: ShardError) -> None:
        if not isinstance(exc, SampleError):
            raise exc
        report.add("decode", f"{exc} (sample not checked)", rel, exc.key)

    samples = iter_shard(path, bad_sample)
    while True:
        try:
            item = next(samples)
        except StopIteration:
            return
        except ShardError as exc:
            report.add("decode", f"{exc} (the samples after this point were not checked)", rel)
            raise
        yield item


def _check_record_keys(
    rel: str, record: dict[str, Any], keys: list[str], unrecorded: bool, report: CheckReport
) -> None:
    """The shard holds the keys, in order, and the sample count its manifest record lists."""
    listed = record.get("keys")
    if isinstance(listed, list) and listed != keys:
        extra, absent = sorted(set(keys) - set(listed)), sorted(set(listed) - set(keys))
        why = f"holds keys {extra} that its dataset.json record does not list" if extra else ""
        if absent:
            why += ("; " if why else "") + f"lacks keys {absent} that its dataset.json record lists"
        report.add("key_to_shard", why or "holds its keys in another order than its dataset.json record", rel)
    if not unrecorded and record.get("samples") != len(keys):
        report.add("key_to_shard", f"holds {len(keys)} samples, dataset.json says {record.get('samples')}", rel)
