"""yonosplat.allocator: the command line's processes reuse freed big blocks instead of
faulting in fresh pages for each (glibc), seen in glibc's own accounting of a real
allocation (mallinfo2)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

_LIBC, _LIBC_VERSION = platform.libc_ver()
# mallinfo2, which the probe reads, is glibc 2.33's.
GLIBC = platform.system() == "Linux" and _LIBC == "glibc" and \
    tuple(int(part) for part in _LIBC_VERSION.split(".")[:2]) >= (2, 33)

_PROBE = """
import ctypes, sys
import numpy as np
from yonosplat.allocator import keep_freed_memory

class MallInfo2(ctypes.Structure):  # glibc's struct mallinfo2
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
tuned = keep_freed_memory() if sys.argv[1] == "tune" else False
block = np.ones(16 << 20, np.float32)  # 64 MiB
mapped = libc.mallinfo2().hblkhd  # bytes in blocks of their own mmap
del block
kept = libc.mallinfo2().fordblks  # free bytes kept in the heap for reuse
print(tuned, mapped >> 20, kept >> 20)
"""


def _probe(mode: str, **env) -> tuple[bool, int, int]:
    done = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env}, check=True)
    tuned, mapped, kept = done.stdout.split()
    return tuned == "True", int(mapped), int(kept)


@pytest.mark.skipif(not GLIBC, reason="the thresholds are glibc's")
def test_a_freed_big_block_stays_in_the_heap_for_reuse():
    """By default glibc maps a 64 MiB block on its own and unmaps it when freed (the next
    one is faulted in afresh); tuned, it comes from the heap and stays there once freed."""
    untuned, mapped, kept = _probe("default")
    assert not untuned and mapped >= 64 and kept < 64
    tuned, mapped, kept = _probe("tune")
    assert tuned and mapped < 64 and kept >= 64


def test_the_environment_variable_turns_it_off():
    tuned, _, _ = _probe("tune", YONOSPLAT_KEEP_FREED_MEMORY="0")
    assert not tuned
