"""synthgen.core.memory: glibc's heap figures, and the fixed mmap threshold of steady_heap.

Each case runs in a fresh interpreter, since mallopt changes the allocator of the whole
process for good.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from synthgen.core.memory import heap_usage

pytestmark = pytest.mark.skipif(heap_usage() is None, reason="needs glibc 2.33+ (mallinfo2)")

# Allocate and free an 8 MB block (mmapped: above the starting threshold), then allocate
# 2 MB blocks: glibc's dynamic threshold has risen to 8 MB by then, so by default they
# come from the heap; with steady_heap they are mmapped.
_PROBE = textwrap.dedent(
    """
    import ctypes, sys
    from synthgen.core.memory import heap_usage, steady_heap
    if sys.argv[1] == "steady":
        assert steady_heap()
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = (ctypes.c_void_p,)
    libc.free(libc.malloc(8 << 20))
    before = heap_usage()
    blocks = [libc.malloc(2 << 20) for _ in range(4)]
    after = heap_usage()
    print(after["mmapped_mb"] - before["mmapped_mb"], after["in_use_mb"] - before["in_use_mb"])
    """
)


def _probe(mode: str) -> tuple[float, float]:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True).stdout
    mmapped, in_use = map(float, out.split())
    return mmapped, in_use


def test_large_blocks_come_from_the_heap_by_default_and_from_mmap_with_steady_heap():
    mmapped, in_use = _probe("default")
    assert mmapped < 1.0 and in_use >= 8.0  # four 2 MB blocks carved from the heap
    mmapped, in_use = _probe("steady")
    assert mmapped >= 8.0 and in_use < 1.0  # mmapped, so freeing them returns them to the system


def test_heap_usage_reports_an_allocation_in_use():
    import ctypes

    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = (ctypes.c_void_p,)
    before = heap_usage()
    blocks = [libc.malloc(1000) for _ in range(2000)]  # 2 MB of small blocks: heap, not mmap
    after = heap_usage()
    for b in blocks:
        libc.free(b)
    assert after["in_use_mb"] - before["in_use_mb"] >= 1.9
    assert all(v >= 0 for v in after.values())
