"""Keep freed memory for reuse in yonosplat's own processes (glibc only).

Every render allocates a few hundred MB of short-lived arrays (tile lists, gathered rows,
gradient rows). glibc serves each block above 32 MB with a fresh mmap and unmaps it when
freed, so the next step pays a page fault and the kernel's zeroing for every 4 KiB page of
it again, on every step of a refinement. Raising the mmap and trim thresholds makes those blocks come from the heap and stay
there once freed, so later steps reuse them.

This is process-wide, which is why only the command line (and so the worker, which it
starts) calls it; a library call in someone else's process, Blender's included, leaves
their allocator alone. YONOSPLAT_KEEP_FREED_MEMORY=0 turns it off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks up to this size come from the heap; this much free memory at its top stays mapped.
MMAP_THRESHOLD = 1 << 30
TRIM_THRESHOLD = 1 << 30


def keep_freed_memory() -> bool:
    """Set glibc's thresholds as above; True when they were set, False where there is no
    glibc (macOS, Windows, musl), mallopt refuses them, or the variable turns it off."""
    if os.environ.get("YONOSPLAT_KEEP_FREED_MEMORY", "1") == "0":
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
