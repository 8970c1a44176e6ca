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


_REUSE_PROBE = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    from synthgen.core.memory import heap_usage, keep_freed_pages
    applied = keep_freed_pages() if sys.argv[1] == "keep" else None
    faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    rng = np.random.default_rng(0)
    x = rng.random((480, 640, 3), dtype=np.float32)  # 3.7 MB: an image's float32 array
    def image_step():  # four image-sized arrays alive at once, then all freed, as a finishing step does
        arrays = [x * np.float32(k) for k in range(4)]
        return sum(float(a[0, 0, 0]) for a in arrays)
    for _ in range(3):  # warm up: the heap reaches its size
        image_step()
    before, mmapped = faults(), heap_usage()["mmapped_mb"]
    for _ in range(10):
        image_step()
    print(applied, faults() - before, heap_usage()["mmapped_mb"] - mmapped)
    """
)


def test_keep_freed_pages_lets_image_temporaries_reuse_their_pages():
    """Without it, glibc hands freed MB-sized blocks back and faults their pages in again on
    the next allocation (about 900 faults per 3.7 MB); with it, they stay in the heap."""

    def run(mode: str) -> tuple[str, int]:
        out = subprocess.run([sys.executable, "-c", _REUSE_PROBE, mode], capture_output=True, text=True, check=True)
        applied, faults, _ = out.stdout.split()
        return applied, int(faults)

    applied, kept = run("keep")
    _, default = run("default")
    assert applied == "True"
    assert kept < 200  # 40 arrays of 3.7 MB: 36,000 page faults if each were fresh
    assert default > 10 * max(kept, 100)  # the default really does fault them in again
