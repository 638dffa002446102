"""A command's output folder, written as a whole or not at all.

``OutputSet(out, owned)`` checks before any work that ``out`` can be written (no file
stands in its way, the folder can be created, the disk has room, and nothing but this
command's own earlier outputs lives in it). ``staging()`` then gives a temporary
sibling folder to write into; when the block ends without an error that folder takes
the place of ``out`` in one atomic exchange of names (Linux renameat2), or two renames
elsewhere. An error or a kill at any point leaves the previous contents of ``out`` as
they were.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import fnmatch
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

from ..errors import InputError

_RENAME_EXCHANGE = 2  # linux/fs.h


def _nearest_existing(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate
    return Path(path.anchor or ".")


def check_writable(out: str | os.PathLike, option: str = "--out", expected_bytes: int = 0) -> None:
    """InputError naming ``out`` and the fix unless a folder can be made (or used) there and written.

    No file may stand at ``out``; the nearest existing ancestor must be a folder in which a
    file can be created (this catches read-only file systems); the disk must have
    ``expected_bytes`` free.
    """
    out = Path(out).absolute()
    if out.exists() and not out.is_dir():
        raise InputError(f"{option} {out}: a file of that name is in the way; give a folder path "
                         f"(a new or empty folder, or one this command wrote before)")
    base = _nearest_existing(out.parent)
    if not base.is_dir():
        raise InputError(f"{option} {out}: {base} is a file, so the folder cannot be created there; "
                         f"choose another path")
    try:
        probe = tempfile.mkdtemp(prefix=".yonosplat-write-check.", dir=base)
        os.rmdir(probe)
    except OSError as exc:
        raise InputError(f"{option} {out}: cannot write in {base} ({exc.strerror}); choose a writable "
                         f"folder") from None
    free = shutil.disk_usage(base).free
    if expected_bytes and free < expected_bytes:
        raise InputError(f"{option} {out}: about {expected_bytes / 2**20:.0f} MiB are needed but only "
                         f"{free / 2**20:.0f} MiB are free on that disk; free some space or choose another disk")


class OutputSet:
    """``out``: the folder; ``owned``: glob patterns of the entries the command writes there."""

    def __init__(self, out: str | os.PathLike, owned: Iterable[str], option: str = "--out"):
        self.out = Path(out).absolute()
        self.owned = tuple(owned)
        self.option = option

    def _owns(self, name: str) -> bool:
        return any(fnmatch.fnmatch(name, pattern) for pattern in self.owned)

    def check(self, expected_bytes: int = 0) -> None:
        """Raise InputError naming ``out`` and the fix if the outputs cannot be written there."""
        check_writable(self.out, self.option, expected_bytes)
        if self.out.is_dir():
            # Hidden files count too (.gitkeep, .DS_Store): the swap would drop them.
            foreign = sorted(p.name for p in self.out.iterdir() if not self._owns(p.name))
            if foreign:
                shown = ", ".join(foreign[:5]) + (" ..." if len(foreign) > 5 else "")
                raise InputError(f"{self.option} {self.out}: holds files this command did not write ({shown}); the "
                                 f"whole folder is replaced by the new outputs, so give a new or empty folder")

    @contextlib.contextmanager
    def staging(self) -> Iterator[Path]:
        """A new empty folder beside ``out``; it becomes ``out`` when the block succeeds."""
        out = self.out
        out.parent.mkdir(parents=True, exist_ok=True)
        aside = _aside(out)
        if not out.exists() and aside.is_dir():  # a run killed between the two renames: the old set is back
            os.rename(aside, out)
        for stale in out.parent.glob(f".{out.name}.*.partial"):  # new sets of killed runs
            shutil.rmtree(stale, ignore_errors=True)
        staged = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
        try:
            yield staged
            _replace_folder(staged, out)
        finally:
            shutil.rmtree(staged, ignore_errors=True)


def _replace_folder(new: Path, out: Path) -> None:
    """Put ``new`` at ``out``; afterwards ``new`` holds the old contents (or is gone)."""
    if not out.exists():
        os.rename(new, out)
        return
    if _exchange(new, out):
        return
    # No atomic exchange here: move the old set aside first, so that a crash between the
    # two renames leaves it complete beside ``out`` (the next run puts it back).
    aside = _aside(out)
    shutil.rmtree(aside, ignore_errors=True)
    os.rename(out, aside)
    os.rename(new, out)
    os.rename(aside, new)


def _aside(out: Path) -> Path:
    return out.with_name(f".{out.name}.old-set")


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where that is unavailable."""
    name = ctypes.util.find_library("c")
    if os.name != "posix" or name is None:
        return False
    try:
        renameat2 = ctypes.CDLL(name, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    result = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    return result == 0
