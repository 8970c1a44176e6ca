"""A long-lived renderer process's memory: where it is (glibc's heap, in use and free, and
the rest), and how glibc is told to keep the pages an image's arrays use.

The soak (bench/soak.py) reads `heap_usage` every 100 images: a resident set that grows
while Python's own allocations and everything outside the heap stay flat points at native
code's allocations (in use) or at fragmentation (free space inside the heap).

`keep_freed_pages` is called by every renderer process (synthgen render's workers, the
online DataLoader workers): each image allocates and frees the same few-MB arrays, and
with glibc's default thresholds those pages go back to the kernel on free and are
faulted in again, zero-filled, on the next allocation.
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["heap_usage", "keep_freed_pages"]

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameters, glibc malloc.h


class _Mallinfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                     "keepcost")
    ]  # fmt: skip


def _glibc():
    """The C library when it is glibc with mallinfo2 (2.33+), else None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallinfo2.restype = _Mallinfo2
    except (OSError, AttributeError):
        return None
    return libc


def heap_usage() -> dict[str, float] | None:
    """glibc's heap in MB: in use, free inside the heap, the heap's size, and mmapped blocks.

    Returns None where the C library is not glibc 2.33+. mallinfo2 covers the main
    heap and the per-thread arenas; memory a library maps itself (Python's small-object
    arenas, TBB's pools, the libraries' code) is outside it: resident set minus
    (heap + mmapped) is that part.
    """
    libc = _glibc()
    if libc is None:
        return None
    info = libc.mallinfo2()
    mb = 1024.0 * 1024.0
    return {
        "in_use_mb": info.uordblks / mb,
        "free_mb": info.fordblks / mb,
        "heap_mb": info.arena / mb,
        "mmapped_mb": info.hblkhd / mb,
    }


def keep_freed_pages(mmap_threshold_mb: int = 32, trim_threshold_mb: int = 256) -> bool:
    """Have glibc keep the pages of freed large blocks in the process for the next ones.

    Blocks up to `mmap_threshold_mb` (32 MB, glibc's largest; a 640x480x3 float32 image
    is 3.7 MB) come from the heap instead of a fresh mapping each, and up to
    `trim_threshold_mb` of free memory at the heap's top stays there. The cost is a
    resident set that holds its high-water mark of image arrays; the gain is that
    numpy and OpenCV temporaries stop paying a zero-filled page fault per 4 kB (measured
    in BENCHMARKS.md, "Rendering": the colour augmentation of a 640x480 image
    23.6 -> 11.3 ms). Setting both also stops glibc's dynamic adjustment of
    the thresholds.

    Returns:
        True when both were set (glibc), False elsewhere or when glibc refused a value.
    """
    libc = _glibc()
    if libc is None:
        return False
    mb = 1024 * 1024
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold_mb) * mb)) and bool(
        libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold_mb) * mb)
    )
