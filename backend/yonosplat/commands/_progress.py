"""A tqdm progress bar driven by the backend's progress(stage, fraction) callbacks."""

from __future__ import annotations

import contextlib
import sys
from typing import Iterator

from tqdm import tqdm


@contextlib.contextmanager
def progress_bar(description: str) -> Iterator:
    bar = tqdm(total=100, desc=description, unit="%", file=sys.stderr, leave=True,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix} [{elapsed}]")

    def update(stage: str, fraction: float) -> None:
        target = int(round(100 * min(max(fraction, 0.0), 1.0)))
        if target > bar.n:
            bar.update(target - bar.n)
        bar.set_postfix_str(stage, refresh=True)

    try:
        yield update
    finally:
        bar.close()
