"""Checks that every reader of numbers from a file shares (PLY, camera files), so a bad
value gets the same clear message in the command line and in Blender."""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def require_finite(where: str, what: str, values: np.ndarray, item: str = "row") -> None:
    """InputError naming ``where``, the count of NaN/infinite entries in ``what`` and the first one."""
    values = np.asarray(values)
    bad = ~np.isfinite(values)
    if bad.any():
        rows = np.flatnonzero(bad.reshape(len(values), -1).any(axis=1)) if values.ndim else np.array([0])
        raise InputError(f"{where}: {int(bad.sum()):,} NaN or infinite value(s) in {what}, the first in {item} "
                         f"{int(rows[0])}; the file is corrupt or was written by a broken tool")


def read_input_file(path, kind: str) -> bytes:
    """The bytes of an input file, or InputError naming it (missing, a folder, unreadable).

    ``kind`` says what was expected, e.g. "a Gaussian splat .ply".
    """
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file; pass the path of {kind}") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder; pass the path of {kind}") from None
    except PermissionError:
        raise InputError(f"{path}: cannot be read (permission denied); pass a readable file") from None
