"""One entry point for every Gaussian splat file format: the format comes from the file
name (``.compressed.ply`` before ``.ply``), or, for reading, from the header where a
``.ply`` is really a compressed PLY.

| format | extension | keeps | loses |
|---|---|---|---|
| 3DGS PLY | .ply | everything, float32 | nothing |
| compressed PLY (PlayCanvas) | .compressed.ply | all SH bands | quantised per chunk of 256 |
| SPZ (Niantic) | .spz | all SH bands | quantised (fixed point, 8/5/4 bits) |
| .splat (antimatter15) | .splat | base colour | SH bands; 8-bit colour and rotation |
"""

from __future__ import annotations

import os
from pathlib import Path

from ..core import GaussianScene
from ..errors import InputError
from .ply import read_ply, write_ply

FORMATS = {"ply": ".ply", "compressed-ply": ".compressed.ply", "spz": ".spz", "splat": ".splat"}


def format_of(path: str | os.PathLike) -> str:
    name = Path(path).name.lower()
    for key, extension in sorted(FORMATS.items(), key=lambda item: -len(item[1])):
        if name.endswith(extension):
            return key
    raise InputError(f"{path}: unknown splat file type; use one of {', '.join(FORMATS.values())}")


def read_splats(path: str | os.PathLike) -> GaussianScene:
    """Any supported splat file -> GaussianScene (PLY axes, activated values)."""
    kind = format_of(path)
    if kind in ("ply", "compressed-ply"):
        return read_ply(path)  # it recognises a compressed PLY by its header, whatever the name
    if kind == "spz":
        from .spz import read_spz

        return read_spz(path)
    from .splat import read_splat

    return read_splat(path)


def write_splats(path: str | os.PathLike, scene: GaussianScene) -> dict:
    """Write ``scene`` in the format of ``path``'s extension (atomically).

    Returns {"format": ..., "quantised": what was dropped or rounded, or None when lossless}.
    """
    kind = format_of(path)
    if kind == "ply":
        write_ply(path, scene)
        return {"format": "PLY", "quantised": None}
    if kind == "compressed-ply":
        from .compressed_ply import write_compressed_ply

        return write_compressed_ply(path, scene)
    if kind == "spz":
        from .spz import write_spz

        return write_spz(path, scene)
    from .splat import write_splat

    return write_splat(path, scene)
