"""Checks that every reader of numbers from a file shares (PLY, camera files), so a bad
value gets the same clear message in the command line and in Blender."""

from __future__ import annotations

import errno
import math
import mmap
import os
import stat

import numpy as np

from ..errors import InputError


READ_ADVICE = "the file is corrupt or was written by a broken tool"


def require_finite(where: str, what: str, values: np.ndarray, item: str = "row", advice: str = READ_ADVICE) -> None:
    """InputError naming ``where``, the count of NaN/infinite entries in ``what`` and the first one."""
    values = np.asarray(values)
    bad = ~np.isfinite(values)
    if bad.any():
        rows = np.flatnonzero(bad.reshape(len(values), -1).any(axis=1)) if values.ndim else np.array([0])
        raise InputError(f"{where}: {int(bad.sum()):,} NaN or infinite value(s) in {what}, the first in {item} "
                         f"{int(rows[0])}; {advice}")


def require_writable_scene(scene, where: str) -> None:
    """InputError naming ``where`` (the scene's source: an object, a file) when a Gaussian holds
    a NaN or infinite value or a negative scale. Every writer calls it before writing, so no
    file is made that the readers refuse; numpy only, so the add-on calls it too."""
    advice = "nothing was written; remove or fix those Gaussians first"
    for what, values in (("positions", scene.means), ("scales", scene.scales), ("rotations", scene.rotations),
                         ("opacities", scene.opacities), ("colours (SH)", scene.sh)):
        require_finite(where, what, values, item="Gaussian", advice=advice)
    negative = np.flatnonzero((np.asarray(scene.scales) < 0).any(axis=1)) if len(scene.scales) else []
    if len(negative):
        raise InputError(f"{where}: {len(negative):,} Gaussian(s) have a negative scale, the first Gaussian "
                         f"{int(negative[0])}; scales are standard deviations (>= 0); {advice}")


def system_read_error(path, exc: BaseException, kind: str) -> InputError | None:
    """An InputError naming ``path`` when ``exc`` is the system refusing to read it (permission
    denied, a folder, an I/O error: an OSError with an errno), else None: then the content is
    at fault, and the caller says how. Libraries raise errno-less OSErrors for bad data."""
    if not isinstance(exc, OSError) or exc.errno is None:
        return None
    if isinstance(exc, FileNotFoundError):
        return InputError(f"{path}: no such file; pass the path of {kind}")
    if isinstance(exc, IsADirectoryError):
        return InputError(f"{path}: is a folder; pass the path of {kind}")
    if isinstance(exc, PermissionError):
        return InputError(f"{path}: cannot be read (permission denied); make it readable or pass another file")
    if exc.errno == errno.ELOOP:
        return InputError(f"{path}: is a loop of symbolic links; pass the path of {kind} itself")
    return InputError(f"{path}: cannot be read ({exc.strerror or exc}); check the disk, or pass another file")


def read_input_file(path, kind: str) -> bytes:
    """The bytes of an input file, or InputError naming it (missing, a folder, unreadable).

    ``kind`` says what was expected, e.g. "a Gaussian splat .ply".
    """
    try:
        _require_regular_file(path, kind)
        return path.read_bytes()
    except OSError as exc:
        error = system_read_error(path, exc, kind)
        if error is None:
            raise
        raise error from None


def _require_regular_file(path, kind: str) -> None:
    """A pipe, socket or device would block or never end: only regular files are read (a
    folder goes on to the system's own error, which system_read_error names)."""
    if not stat.S_ISREG(path.stat().st_mode) and not path.is_dir():
        raise InputError(f"{path}: is not a regular file (a pipe, socket or device); pass the path of {kind}")


def map_input_file(path, kind: str):
    """Like ``read_input_file``, but the file's pages mapped read-only instead of copied: the
    bytes-like result (an mmap; b"" for an empty file) slices, finds and backs numpy arrays
    like bytes, without a second copy of a large file in memory."""
    try:
        _require_regular_file(path, kind)
        with open(path, "rb") as handle:
            if os.fstat(handle.fileno()).st_size == 0:
                return b""
            # MAP_POPULATE (Linux) maps every page at once rather than one page fault at a time
            populate = getattr(mmap, "MAP_POPULATE", 0)
            if populate and hasattr(mmap, "MAP_PRIVATE"):
                return mmap.mmap(handle.fileno(), 0, flags=mmap.MAP_PRIVATE | populate, prot=mmap.PROT_READ)
            return mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
    except OSError as exc:
        error = system_read_error(path, exc, kind)
        if error is None:
            raise
        raise error from None


# A camera's numbers are checked where they are read, so a bad one is reported with its
# file and frame before any work. The bounds lie far outside any real camera, and outside
# what the network can predict (its focal is floored at 1e-3 of the image's shorter side):
# focal lengths from 1e-4 of the shorter side to 1e5 of the longer, a principal point
# within an image's width of the image, images up to 16384 pixels a side (a render of
# one is 268 million pixels), positions within 1e7 scene units.
MAX_IMAGE_SIDE = 16384
FOCAL_RANGE = (1e-4, 1e5)
MAX_CAMERA_DISTANCE = 1e7


def check_image_size(where: str, width, height) -> tuple[int, int]:
    """(width, height) as ints, or InputError naming ``where``: whole numbers of pixels in range."""
    sizes = []
    for key, value in (("w", width), ("h", height)):
        number = _plain_number(value)
        if number is None or not 1 <= number <= MAX_IMAGE_SIDE or number != int(number):  # inf, NaN: range first
            raise InputError(f"{where}: image size {key}={value!r} is impossible; give the image's {key} "
                             f"as a whole number of pixels from 1 to {MAX_IMAGE_SIDE}")
        sizes.append(int(number))
    return sizes[0], sizes[1]


def check_pinhole(where: str, fx, fy, cx, cy, width: int, height: int,
                  names: tuple[str, str, str, str] = ("fl_x", "fl_y", "cx", "cy")) -> None:
    """InputError naming ``where`` and the value unless fx, fy, cx, cy (pixels) can belong to a
    real pinhole camera with a ``width`` x ``height`` image."""
    for name, value, side in zip(names, (fx, fy, cx, cy), (width, height, width, height)):
        number = _plain_number(value)
        if number is None or not math.isfinite(number):
            raise InputError(f"{where}: {name}={value!r} is not a finite number of pixels")
        if name in names[:2]:
            low, high = FOCAL_RANGE[0] * min(width, height), FOCAL_RANGE[1] * max(width, height)
            if not low <= number <= high:
                raise InputError(f"{where}: focal length {name}={value!r} is impossible for a {width}x{height} "
                                 f"image; give it in pixels, between {low:g} and {high:g}")
        elif not -side <= number <= 2 * side:
            raise InputError(f"{where}: principal point {name}={value!r} lies far outside the {side}-pixel "
                             f"image; give it in pixels (the image centre is {side / 2:g})")


def focal_from_angle(where: str, key: str, angle, side: int) -> float:
    """The focal length in pixels of a field of view ``angle`` (radians) across ``side`` pixels."""
    number = _plain_number(angle)
    if number is None or not 0 < number < math.pi:
        raise InputError(f"{where}: {key}={angle!r} is not a field of view; give it in radians, between 0 and "
                         f"pi (exclusive), or give the focal length in pixels instead")
    return 0.5 * side / math.tan(0.5 * number)


def check_camera_position(where: str, c2w: np.ndarray) -> None:
    distance = float(np.linalg.norm(c2w[:3, 3]))
    if distance > MAX_CAMERA_DISTANCE:
        raise InputError(f"{where}: the camera sits {distance:g} units from the origin (more than "
                         f"{MAX_CAMERA_DISTANCE:g}); the pose is corrupt or in the wrong unit")


def _plain_number(value):
    """``value`` as a float when it is a real number (not a bool or a string), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return None
    try:
        return float(value)
    except OverflowError:  # an int beyond float range
        return math.inf if value > 0 else -math.inf
