"""antimatter15's ``.splat``: 32 bytes a splat, no header, no SH (numpy only).

Per splat, little endian: position (3 float32), scale (3 float32, standard deviations),
colour and opacity (4 uint8: 255 * (0.5 + SH_C0 * f_dc), 255 * opacity), rotation
(4 uint8: 128 + 128 * q for the unit quaternion w, x, y, z). PLY axes.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..core.sh import SH_C0
from .atomic import atomic_write
from .checks import read_input_file, require_finite, require_writable_scene
from ..core import GaussianScene

RECORD = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("colour", "u1", 4), ("rotation", "u1", 4)])


def write_splat(path: str | os.PathLike, scene: GaussianScene) -> dict:
    """Write ``scene`` as .splat (atomically); returns what was dropped and quantised."""
    require_writable_scene(scene, f"{path}: cannot write")
    n = scene.num_gaussians
    table = np.empty(n, dtype=RECORD)
    table["position"] = scene.means
    table["scale"] = scene.scales
    colour = np.empty((n, 4))
    colour[:, :3] = (0.5 + SH_C0 * np.asarray(scene.sh[:, 0], dtype=np.float64)) * 255.0
    colour[:, 3] = np.asarray(scene.opacities, dtype=np.float64) * 255.0
    table["colour"] = np.clip(np.round(colour), 0, 255)
    quats = np.asarray(scene.rotations, dtype=np.float64)
    quats = quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12)
    table["rotation"] = np.clip(np.round(quats * 128.0 + 128.0), 0, 255)
    with atomic_write(path, "wb") as handle:
        handle.write(table.tobytes())
    dropped = f"SH degree {scene.sh_degree} bands dropped (.splat keeps the base colour only); " \
        if scene.sh_degree else ""
    return {"format": ".splat", "quantised": f"{dropped}colours, opacities and rotations to 8 bits"}


def read_splat(path: str | os.PathLike) -> GaussianScene:
    path = Path(path)
    raw = read_input_file(path, "a .splat file")
    if len(raw) % RECORD.itemsize:
        raise InputError(f"{path}: {len(raw):,} bytes is not a whole number of 32-byte .splat records; the file is "
                         f"truncated or not a .splat file")
    table = np.frombuffer(raw, dtype=RECORD)
    require_finite(str(path), "positions", table["position"], item="splat")
    require_finite(str(path), "scales", table["scale"], item="splat")
    if (table["scale"] < 0).any():
        first = int(np.flatnonzero((table["scale"] < 0).any(axis=1))[0])
        raise InputError(f"{path}: negative scale at splat {first}; .splat stores standard deviations, so this is "
                         f"not a .splat file")
    quats = (table["rotation"].astype(np.float64) - 128.0) / 128.0
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    quats = np.where(norm > 0, quats / np.where(norm > 0, norm, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))
    colour = table["colour"].astype(np.float64) / 255.0
    return GaussianScene(means=table["position"].astype(np.float32), scales=table["scale"].astype(np.float32),
                         rotations=quats.astype(np.float32), opacities=colour[:, 3].astype(np.float32),
                         sh=((colour[:, :3] - 0.5) / SH_C0)[:, None, :].astype(np.float32))
