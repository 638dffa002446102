"""Row blocks on all cores, for the numpy code of the splat formats.

numpy's ufuncs, casts, copies and fancy indexing release the GIL on large arrays, so
threads that each encode or decode a disjoint range of splats use every core. Blocks of
a few ten thousand splats also keep each step's temporaries in cache, which makes even
one core faster than whole-array passes over a million splats.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

BLOCK_ROWS = 1 << 15  # read at each call, so tests can make blocks small


def row_blocks(count: int, rows: int | None = None, multiple: int = 1) -> list[tuple[int, int]]:
    """[(start, stop), ...] covering range(count); every start is a multiple of ``multiple``
    (for formats whose records come in groups, such as compressed PLY's chunks of 256)."""
    rows = BLOCK_ROWS if rows is None else rows
    rows = max(multiple, rows // multiple * multiple)
    return [(start, min(start + rows, count)) for start in range(0, count, rows)]


def for_row_blocks(count: int, work: Callable[[int, int], None], rows: int | None = None, multiple: int = 1,
                   threads: int | None = None) -> None:
    """Call ``work(start, stop)`` for each row block, on a thread per core. The first
    exception a block raises is raised here; blocks not yet started are dropped."""
    blocks = row_blocks(count, rows, multiple)
    threads = min(threads or os.cpu_count() or 1, len(blocks))
    if threads <= 1:
        for start, stop in blocks:
            work(start, stop)
        return
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="yonosplat-io")
    try:
        for future in [pool.submit(work, start, stop) for start, stop in blocks]:
            future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
