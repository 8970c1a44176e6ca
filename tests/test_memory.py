"""synthgen.core.memory.heap_usage: glibc's heap figures the soak benchmark reports."""

from __future__ import annotations

import ctypes
import subprocess
import sys
import textwrap

import pytest

from synthgen.core.memory import heap_usage

pytestmark = pytest.mark.skipif(heap_usage() is None, reason="needs glibc 2.33+ (mallinfo2)")


def _libc():
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = (ctypes.c_size_t,)
    libc.free.argtypes = (ctypes.c_void_p,)
    return libc


def test_small_blocks_count_as_heap_in_use_until_freed():
    libc = _libc()
    before = heap_usage()
    blocks = [libc.malloc(1000) for _ in range(2000)]  # 2 MB of small blocks: the heap, not mmap
    during = heap_usage()
    for b in blocks:
        libc.free(b)
    after = heap_usage()
    assert during["in_use_mb"] - before["in_use_mb"] >= 1.9
    assert during["heap_mb"] >= during["in_use_mb"]
    assert during["in_use_mb"] - after["in_use_mb"] >= 1.9  # freed: no longer in use (free or returned)
    assert all(v >= 0 for v in during.values())


def test_a_large_block_is_mmapped_outside_the_heap():
    # In a fresh interpreter: libraries loaded by other tests (Blender's among them) may
    # change this process's allocator settings.
    probe = textwrap.dedent(
        """
        import ctypes
        from synthgen.core.memory import heap_usage
        libc = ctypes.CDLL("libc.so.6")
        libc.malloc.restype = ctypes.c_void_p
        libc.malloc.argtypes = (ctypes.c_size_t,)
        before = heap_usage()
        block = libc.malloc(64 << 20)  # above any mmap threshold glibc sets itself (32 MB at most)
        during = heap_usage()
        print(during["mmapped_mb"] - before["mmapped_mb"], during["in_use_mb"] - before["in_use_mb"])
        """
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    mmapped, in_use = map(float, out.split())
    assert mmapped >= 63.9
    assert abs(in_use) < 1.0
