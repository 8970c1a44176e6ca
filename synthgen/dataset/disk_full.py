"""A full disk while a render writes: one error naming the file, the free bytes and the way out.

ENOSPC, EDQUOT, or EFBIG from a file size limit (ulimit -f) all become a DiskFullError: it
recurs on every try until space is freed, so `synthgen render` stops at once (the partial
shard removed, the manifest left as the last whole one) and the same command resumes.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from synthgen.core.files import write_json_atomic

__all__ = ["DISK_FULL_ERRNOS", "DiskFullError", "disk_full_as_error", "disk_full_error", "write_json_or_disk_full"]

DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)  # EFBIG: a file size limit (ulimit -f)


class DiskFullError(RuntimeError):
    """No space (or a file size limit) while writing a file of the run; the same command resumes."""


def disk_full_error(path: str | Path, exc: OSError) -> DiskFullError:
    """The DiskFullError for an OSError of DISK_FULL_ERRNOS while writing `path`: the file, free bytes, the way out."""
    path = Path(path)
    try:
        stat = os.statvfs(path.parent)
        free = f"{stat.f_bavail * stat.f_frsize} bytes free"
    except OSError:
        free = "free space unknown"
    why = "a file size limit (ulimit -f) reached" if exc.errno == errno.EFBIG else exc.strerror or "no space"
    return DiskFullError(f"disk full writing {path}: {free} ({why}); free space and rerun the same command to resume")


@contextmanager
def disk_full_as_error(path: str | Path) -> Iterator[None]:
    """Within the block an OSError of DISK_FULL_ERRNOS becomes the DiskFullError naming `path`."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in DISK_FULL_ERRNOS:
            raise
        raise disk_full_error(path, exc) from None


def write_json_or_disk_full(path: Path, data: Any) -> None:
    """write_json_atomic (the old file stays whole on failure), a full disk raised as DiskFullError."""
    with disk_full_as_error(path):
        write_json_atomic(path, data)
