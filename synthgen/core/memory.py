"""Where a long-lived renderer process's memory is: glibc's heap, in use and free, and the rest.

The soak (bench/soak.py) reads it every 100 images: a resident set that grows while
Python's own allocations and everything outside the heap stay flat points at native
code's allocations (in use) or at fragmentation (free space inside the heap).
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["heap_usage"]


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
