"""The one folder lock: an exclusive flock on FOLDER/.synthgen.lock, held by a single writer at a time.

`synthgen render` takes it without waiting (a second run into the same folder is refused);
the online cache's writers (synthgen.dataset.online) wait for it, each holding it for a
rename and a manifest write. Both take the same lock file, so neither writes while the other
does. The kernel releases a flock when its holder dies, also one killed outright, so a lock
file left behind never blocks anyone; it holds "pid N" of its last holder, for the message.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import IO

__all__ = ["LOCK_NAME", "FolderLock", "FolderLockedError"]

LOCK_NAME = ".synthgen.lock"


class FolderLockedError(RuntimeError):
    """Another process holds the folder's lock (raised only by a lock that does not wait)."""

    def __init__(self, folder: Path, holder: str):
        super().__init__(f"{folder}: locked by {holder}")
        self.folder = folder
        self.holder = holder  # "pid N" of the holder, or "another process"


class FolderLock:
    """An exclusive lock on FOLDER/.synthgen.lock, as a context manager (or `acquire`, then `release`).

    Args:
        folder: the folder to lock (it must exist).
        wait: block until the lock is free; False: raise FolderLockedError when it is held.
    """

    def __init__(self, folder: str | Path, wait: bool = False):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.wait = wait
        self._fh: IO[str] | None = None

    def acquire(self) -> FolderLock:
        """Take the lock and write this process's id into the lock file; returns self.

        Raises:
            FolderLockedError: another process holds it and `wait` is False.
        """
        fh = open(self.path, "a+")  # held until release()
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | (0 if self.wait else fcntl.LOCK_NB))
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise FolderLockedError(self.folder, holder) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}")
        fh.flush()
        self._fh = fh
        return self

    def release(self) -> None:
        """Give the lock up (idempotent)."""
        fh, self._fh = self._fh, None
        if fh is not None:
            fcntl.flock(fh, fcntl.LOCK_UN)
            fh.close()

    def __enter__(self) -> FolderLock:
        return self if self._fh is not None else self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
