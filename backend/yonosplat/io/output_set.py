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
import re
import shutil
import stat
import sys
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

from ..errors import InputError, YoNoSplatError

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


_FS_IOC_GETFLAGS = 0x80086601  # linux/fs.h, on 64-bit
_FS_IMMUTABLE_FL, _FS_APPEND_FL = 0x10, 0x20
_STAGING_TOKEN = re.compile(r"[a-z0-9_]{8}")  # the random part tempfile.mkdtemp puts in a name


def check_replaceable(out: Path, option: str = "--out") -> None:
    """InputError unless the existing folder ``out`` can be swapped for a new one by rename:
    not a mount point, not immutable or append-only, not in a sticky folder (like /tmp)
    that lets only its owner rename it. Checked before the work, so it is not lost at the end."""
    advice = "the whole folder is replaced by the new outputs, so give a folder inside it or another path"
    if os.path.ismount(out):
        raise InputError(f"{option} {out}: is a mount point, which cannot be replaced; {advice}")
    if _attribute_flags(out) & (_FS_IMMUTABLE_FL | _FS_APPEND_FL):
        raise InputError(f"{option} {out}: is marked immutable or append-only (chattr), so it cannot be "
                         f"replaced; {advice}, or clear the flag with chattr -i / -a")
    parent = out.parent.stat()
    user = os.geteuid() if hasattr(os, "geteuid") else 0
    if parent.st_mode & stat.S_ISVTX and user not in (0, parent.st_uid, out.stat().st_uid):
        raise InputError(f"{option} {out}: belongs to another user in a shared folder ({out.parent}), so it "
                         f"cannot be replaced; {advice}")


def _attribute_flags(path: Path) -> int:
    """The folder's Linux inode flags (chattr), or 0 where they cannot be read."""
    if not sys.platform.startswith("linux"):
        return 0
    try:
        import array
        import fcntl

        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            flags = array.array("l", [0])
            fcntl.ioctl(fd, _FS_IOC_GETFLAGS, flags, True)
            return int(flags[0])
        finally:
            os.close(fd)
    except OSError:
        return 0


def _new_folder_mode(out: Path) -> int:
    """The mode the new set gets: that of the folder it replaces, else what the umask allows."""
    if out.is_dir():
        return stat.S_IMODE(out.stat().st_mode)
    return 0o777 & ~_umask()


def _umask() -> int:
    try:  # Linux shows it without changing it
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _staging_folders(out: Path) -> list[Path]:
    """The staging folders of killed runs for exactly ``out`` (names compared as text, not as
    glob patterns: "scan [2024]" and "a*" are plain names)."""
    prefix, suffix = f".{out.name}.", ".partial"
    found = []
    for entry in out.parent.iterdir():
        name = entry.name
        if name.startswith(prefix) and name.endswith(suffix) and len(name) > len(prefix) + len(suffix):
            if _STAGING_TOKEN.fullmatch(name[len(prefix): -len(suffix)]) and entry.is_dir():
                found.append(entry)
    return found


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
            check_replaceable(self.out, self.option)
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
        for stale in _staging_folders(out):  # new sets of killed runs
            shutil.rmtree(stale, ignore_errors=True)
        mode = _new_folder_mode(out)
        staged = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
        try:
            os.chmod(staged, mode)  # mkdtemp makes it 0700; the set keeps the folder's mode
            try:
                yield staged
            except (OSError, YoNoSplatError) as exc:
                renamed = _named_in_out(exc, staged, out)
                if renamed is exc:
                    raise
                raise renamed from exc
            _replace_folder(staged, out)
        finally:
            shutil.rmtree(staged, ignore_errors=True)


def _named_in_out(exc: BaseException, staged: Path, out: Path) -> BaseException:
    """``exc`` as it would read had the file been written straight into ``out``: the user
    never sees the hidden staging folder, which is gone by the time the message shows."""
    if isinstance(exc, OSError):
        if exc.errno is None or not str(exc.filename or "").startswith(str(staged)):
            return exc
        return type(exc)(exc.errno, exc.strerror, str(exc.filename).replace(str(staged), str(out), 1))
    text = str(exc)
    if str(staged) not in text:
        return exc
    try:
        return type(exc)(text.replace(str(staged), str(out)))
    except TypeError:  # an error class with other arguments: keep it as it is
        return exc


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
