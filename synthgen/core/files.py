"""The one atomic file writer: a reader sees the old file or the new one, never half of one.

Every write goes to a sibling temporary file, `.NAME.tmp-PID-TOKEN` (process id plus a
random token, so two processes, or two threads of one, never share a temporary file), is
flushed and fsynced, then renamed over NAME (os.replace: atomic on POSIX within one
filesystem) and the folder is fsynced so the rename itself survives a power cut. On
failure the temporary file is removed and NAME is left as it was.

A temporary file left by a killed process matches `TEMP_GLOB`; a resumed run that holds
the dataset's lock removes those (synthgen.dataset.pipeline).
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

__all__ = [
    "TEMP_GLOB",
    "atomic_open",
    "fsync_dir",
    "temp_path",
    "write_bytes_atomic",
    "write_image_atomic",
    "write_json_atomic",
    "write_text_atomic",
]

TEMP_GLOB = ".*.tmp-*"  # matches every temp_path() name


def temp_path(path: str | Path) -> Path:
    """A fresh sibling temporary name for PATH: `.NAME.tmp-PID-TOKEN`, unique per process and call."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def fsync_dir(folder: str | Path) -> None:
    """fsync a folder so a rename inside it is durable; a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # e.g. Windows: directories cannot be opened; the rename is still atomic
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_open(path: str | Path, mode: str = "wb", fsync: bool = True, **kwargs: Any) -> Iterator[IO]:
    """Open a temporary sibling of PATH for writing; on a clean exit it replaces PATH.

    Args:
        path: the final file.
        mode: "wb" or "w" (text; `kwargs` go to open, e.g. newline="").
        fsync: flush the data and the folder to disk before and after the rename. Off only
            for files whose loss on a power cut costs nothing (previews, caches).

    Raises:
        ValueError: a mode that does not write a new file.
        OSError: from the filesystem (disk full, permissions); PATH is then unchanged.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode {mode!r} (expected 'w' or 'wb')")
    path = Path(path)
    tmp = temp_path(path)
    try:
        with open(tmp, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
        if fsync:
            fsync_dir(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(path: str | Path, data: bytes, fsync: bool = True) -> None:
    """Write `data` to PATH atomically (see the module docstring)."""
    with atomic_open(path, "wb", fsync=fsync) as fh:
        fh.write(data)


def write_text_atomic(path: str | Path, text: str, fsync: bool = True) -> None:
    """Write UTF-8 `text` to PATH atomically."""
    write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)


def write_json_atomic(path: str | Path, data: Any, fsync: bool = True) -> None:
    """Write `data` as JSON (indent 1, sorted keys) to PATH atomically (manifests, key_to_shard, run.json)."""
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True), fsync=fsync)


def write_image_atomic(path: str | Path, image: Any, fsync: bool = False) -> None:
    """Save a PIL image to PATH atomically, in the format PATH's extension names (as image.save(PATH)).

    fsync is off by default: pictures (previews, contact sheets, stats) cost nothing to
    lose on a power cut; a reader still never sees half of one.

    Raises:
        ValueError: naming PATH, when PIL has no writer for its extension.
    """
    from PIL import Image

    path = Path(path)
    image_format = Image.registered_extensions().get(path.suffix.lower())
    if image_format is None:
        raise ValueError(f"{path}: unknown image extension {path.suffix!r} (expected e.g. .png or .jpg)")
    with atomic_open(path, "wb", fsync=fsync) as fh:
        image.save(fh, format=image_format)
