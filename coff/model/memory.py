"""glibc's handling of the large, short-lived tensors of inference (coff.model.runtime re-exports it).

This module imports neither torch nor a runtime.
"""
from __future__ import annotations

__all__ = ["keep_freed_memory", "malloc_tuned"]

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 32 << 20  # glibc's largest: blocks up to 32 MiB come from the heap (a 360° map is 9 MB)
TRIM_THRESHOLD = 512 << 20  # freed heap memory kept for reuse up to 512 MiB
_malloc_tuned = False


def keep_freed_memory() -> bool:
    """Let glibc reuse freed feature maps instead of mapping fresh pages for each (True if it took).

    Every inference stage makes maps of 9 MB or more (warp, fusion, head); glibc serves each from
    its own mmap and returns it at free, so the next one page-faults all its pages again.  With the
    mmap threshold at its maximum and a high trim threshold, freed maps are reused: the receiver's
    own work 30-40 % less on a 2-vCPU AVX-512 machine (docs/benchmarks.md).  The cost is up to
    TRIM_THRESHOLD of freed memory kept by the process.  Inference commands call it (coff.cli);
    training does not.  A no-op off glibc.
    """
    global _malloc_tuned
    if _malloc_tuned:
        return True
    try:
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(libc.mallopt(_M_TRIM_THRESHOLD,
                                                                                         TRIM_THRESHOLD))
    except (OSError, AttributeError):  # not glibc (macOS, musl, Windows)
        return False
    _malloc_tuned = ok
    return ok


def malloc_tuned() -> bool:
    """Whether :func:`keep_freed_memory` took in this process (timings of "auto" depend on it)."""
    return _malloc_tuned
