"""The one registry of Gaussian splat file formats.

Each entry names a format once: its key (``reconstruct --format``; the add-on's operators
are ``yonosplat.import_<key>`` with ``-`` as ``_``), its file name endings (the first is
what writers append), its label, its reader and writer (``module:function`` in this
package, imported only when used, so Blender loads no format it does not touch), and what
it keeps and loses. ``yonosplat convert``, ``reconstruct --format``, ``render``'s input, the
add-on's File > Import/Export and the README's format table (``format_table()``; run
``python -m yonosplat.io.formats``) are all made from this list.

A file's format comes from its name (the longest matching ending, so ``.compressed.ply``
wins over ``.ply``); a ``.ply`` holding a compressed PLY is recognised by its header.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from pathlib import Path

from ..core import GaussianScene
from ..errors import InputError


@dataclass(frozen=True)
class SplatFormat:
    key: str
    extensions: tuple[str, ...]
    label: str  # short: menus and messages
    title: str  # with its origin: the README's table
    reader: str  # "module:function" in yonosplat.io: function(path) -> GaussianScene
    writer: str  # "module:function": function(path, scene) -> {"format", "quantised"} (anything else: lossless)
    keeps: str
    loses: str

    @property
    def extension(self) -> str:
        """The ending writers give their files."""
        return self.extensions[0]

    @property
    def operator_key(self) -> str:
        """The add-on's operator names: yonosplat.import_<operator_key> and export_<operator_key>."""
        return self.key.replace("-", "_")

    def read(self, path: str | os.PathLike) -> GaussianScene:
        return _function(self.reader)(path)

    def write(self, path: str | os.PathLike, scene: GaussianScene) -> dict:
        written = _function(self.writer)(path, scene)
        return written if isinstance(written, dict) else {"format": self.label, "quantised": None}


def _function(reference: str):
    module, name = reference.split(":")
    return getattr(importlib.import_module(f"{__package__}.{module}"), name)


REGISTRY = (
    SplatFormat("ply", (".ply",), "Gaussian PLY", "3DGS PLY (INRIA)", "ply:read_ply", "ply:write_ply",
                keeps="everything, float32", loses="nothing"),
    SplatFormat("compressed-ply", (".compressed.ply",), "Compressed PLY",
                "Compressed PLY (PlayCanvas, SuperSplat's default)", "ply:read_ply",
                "compressed_ply:write_compressed_ply", keeps="SH degree 0-3",
                loses="per chunk of 256: positions and log scales 11/10/11 bits, colour and opacity 8 bits, "
                      "rotation 10 bits a component, SH 8 bits"),
    SplatFormat("spz", (".spz",), "SPZ", "SPZ (Niantic)", "spz:read_spz", "spz:write_spz", keeps="SH degree 0-3",
                loses="positions 1/4096 (24-bit fixed point), colour and opacity 8 bits, log scale 1/16, "
                      "rotation 10 bits a component, SH at 5 bits (the reference writer keeps 4 for degrees 2-3; "
                      "every reader takes either)"),
    SplatFormat("splat", (".splat",), ".splat", ".splat (antimatter15)", "splat:read_splat", "splat:write_splat",
                keeps="base colour", loses="all SH bands; colour, opacity and rotation 8 bits"),
    SplatFormat("sog", (".sog", "meta.json"), "SOG", "SOG (PlayCanvas): a zip, or a folder's meta.json",
                "sog:read_sog", "sog:write_sog", keeps="SH degree 0-3",
                loses="positions 16 bits a coordinate (log-encoded), scales and colours a 256-entry codebook, "
                      "opacity and rotation 8 bits a component, SH bands a palette of at most 65,536 entries "
                      "(k-means) with a 256-entry codebook"),
    SplatFormat("gltf", (".glb", ".gltf"), "glTF", "glTF 2.0 with `KHR_gaussian_splatting` (Khronos)",
                "gltf:read_gltf", "gltf:write_gltf", keeps="everything, float32",
                loses="nothing (stored in glTF's Y-up axes: a half turn about z)"),
)

FORMATS = {entry.key: entry for entry in REGISTRY}


def _endings() -> list[tuple[str, SplatFormat]]:
    """(ending, format), longest ending first."""
    return sorted(((ending, entry) for entry in REGISTRY for ending in entry.extensions), key=lambda e: -len(e[0]))


def all_extensions() -> list[str]:
    return [ending for entry in REGISTRY for ending in entry.extensions]


def format_of(path: str | os.PathLike) -> SplatFormat:
    name = Path(path).name.lower()
    for ending, entry in _endings():
        if name.endswith(ending):
            return entry
    raise InputError(f"{path}: unknown splat file type; use one of {', '.join(all_extensions())}")


def stem_of(path: str | os.PathLike) -> str:
    """The file name without its format's ending ("scene" for scene.compressed.ply); a SOG
    folder's meta.json is named after its folder."""
    path = Path(path)
    name = path.name
    for ending, _ in _endings():
        if name.lower().endswith(ending):
            stem = name[: len(name) - len(ending)]
            return stem.rstrip(".") or path.parent.name or "splats"
    return path.stem


def check_conversion(source: str | os.PathLike, target: str | os.PathLike) -> None:
    """Refuse, before anything is read, a target of no known format, a folder, or the source
    itself (compared by real path; a symbolic-link loop compares without an error)."""
    format_of(target)
    if Path(target).is_dir():
        raise InputError(f"{target}: is a folder; give the output file's name")
    if os.path.realpath(target) == os.path.realpath(source):
        raise InputError(f"{target}: input and output are the same file; choose another output name")


def read_splats(path: str | os.PathLike) -> GaussianScene:
    """Any registered splat file -> GaussianScene (PLY axes, activated values)."""
    return format_of(path).read(path)


def write_splats(path: str | os.PathLike, scene: GaussianScene) -> dict:
    """Write ``scene`` in the format of ``path``'s ending (atomically).

    Returns {"format": ..., "quantised": what was dropped or rounded, or None when lossless}.
    """
    return format_of(path).write(path, scene)


def format_table() -> str:
    """README.md's table of formats, from the registry."""
    rows = ["| Format | Extension | Keeps | Loses (what `convert` and Export report) |", "|---|---|---|---|"]
    for entry in REGISTRY:
        endings = ", ".join(f"`{ending}`" for ending in entry.extensions)
        rows.append(f"| {entry.title} | {endings} | {entry.keeps} | {entry.loses} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(format_table())
