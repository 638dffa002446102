"""Which files make an image sequence and in what order: the extensions read as images
and as videos, names in natural order, and views picked evenly. The standard library and
numpy only, so that the Blender add-on, which may lack OpenCV and Pillow, lists and orders
folders exactly as the backend does before sending the files to a worker."""

import os
import re
from pathlib import Path

import numpy as np

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".jpe", ".png", ".bmp", ".tif", ".tiff", ".webp", ".gif", ".ppm", ".pgm", ".pnm")
VIDEO_EXTENSIONS = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".wmv", ".flv", ".ts")


def natural_sort_key(name: str) -> tuple:
    """Sort key that orders embedded numbers by value: img2 before img10 (case-insensitive)."""
    parts = re.split(r"(\d+)", name.lower())
    return tuple((0, int(part), part) if part.isdigit() else (1, 0, part) for part in parts)


def is_image_name(name: str | os.PathLike) -> bool:
    """Whether a folder listing takes this file as an image: a known extension, not hidden."""
    name = os.path.basename(name)
    return not name.startswith(".") and os.path.splitext(name)[1].lower() in IMAGE_EXTENSIONS


def images_in_folder(folder: str | os.PathLike) -> list[Path]:
    """The image files of ``folder`` (not hidden ones, not sub-folders), in natural order."""
    found = [p for p in Path(folder).iterdir() if is_image_name(p.name) and p.is_file()]
    return sorted(found, key=lambda p: natural_sort_key(p.name))


def evenly_spaced(count: int, wanted: int) -> list[int]:
    """``wanted`` indices spread evenly over range(count), first and last included, in order."""
    if wanted >= count:
        return list(range(count))
    if wanted == 1:
        return [0]
    # With wanted <= count the spacing is >= 1, so rounding never repeats an index.
    return [int(round(i)) for i in np.linspace(0, count - 1, wanted)]
