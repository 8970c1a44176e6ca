"""The C heap of a long-lived renderer process: where its memory is, and keeping it level.

A persistent Blender renderer whose scene changes every image (other objects shown,
other materials, Cycles' geometry and BVH buffers rebuilt) grows its resident set slowly
although nothing leaks: the soak (bench/soak.py) finds Python's own allocations, Blender's
datablocks and all memory outside glibc's heap flat, and the same scene rendered 1,500
times flat to 0.02 MB. What grows is glibc's main heap, with free space inside it:
buffers of changing sizes, allocated and freed in a changing order, fragment it. glibc
serves large requests from mmap, returned to the system on free, but only above a
threshold it raises itself (up to 32 MiB) each time such a block is freed, so after the
first renders Cycles' multi-megabyte buffers come from the heap and fragment it too.
`steady_heap` fixes the threshold instead, which keeps large buffers out of the heap.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

__all__ = ["STEADY_MMAP_THRESHOLD", "heap_usage", "steady_heap"]

log = logging.getLogger(__name__)

STEADY_MMAP_THRESHOLD = 128 * 1024  # bytes: glibc's default start value, kept fixed
_M_MMAP_THRESHOLD = -3  # mallopt parameter number (glibc malloc.h)


class _Mallinfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                     "keepcost")
    ]  # fmt: skip


def _glibc():
    """The C library when it is glibc with mallopt and mallinfo2 (2.33+), else None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallinfo2.restype = _Mallinfo2
        libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    except (OSError, AttributeError):
        return None
    return libc


def steady_heap(threshold: int = STEADY_MMAP_THRESHOLD) -> bool:
    """Serve every allocation of at least `threshold` bytes from mmap, for the whole process.

    Fixing M_MMAP_THRESHOLD also turns off glibc's dynamic raising of it (and of the trim
    threshold), so a renderer's large per-image buffers go back to the system when freed
    instead of fragmenting the heap (the soak's figures with and without it are in
    BENCHMARKS.md). The cost is an mmap and its page faults per large buffer, small
    beside a render.

    Returns:
        True when set; False where the C library is not glibc (nothing is changed).
    """
    libc = _glibc()
    if libc is None or libc.mallopt(_M_MMAP_THRESHOLD, int(threshold)) != 1:
        log.debug("steady_heap: not glibc, or mallopt refused; the heap keeps its defaults")
        return False
    return True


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
