"""preview.png: a reconstruction's scene rendered from its own input cameras, side by side."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..core.arrays import to_uint8
from ..io.atomic import atomic_write


def render_preview(scene, cameras, path: str | os.PathLike, max_views: int = 3, tile_size: int = 256,
                   background=(0.0, 0.0, 0.0)) -> Path:
    """Render ``scene`` (a `GaussianScene`) from the first ``max_views`` of ``cameras`` (at most
    ``tile_size`` pixels on the longer side each), place them in a row and write a PNG.

    Returns the path written. Uses the CPU rasterizer (a preview must not need a GPU).
    """
    tiles = [render_view(scene, cameras[i], tile_size, background) for i in range(min(max_views, len(cameras)))]
    height = max(t.shape[0] for t in tiles)
    canvas = np.zeros((height, sum(t.shape[1] for t in tiles), 3), dtype=np.uint8)
    x = 0
    for tile in tiles:
        canvas[: tile.shape[0], x: x + tile.shape[1]] = tile
        x += tile.shape[1]
    return write_png(path, canvas)


def render_view(scene, camera, max_side: int, background=(0.0, 0.0, 0.0)) -> np.ndarray:
    """uint8 (H, W, 3) image of ``scene`` seen by one camera, shrunk to at most ``max_side`` pixels a side."""
    from . import render

    with torch.no_grad():
        colours = render(scene, camera.fit_within(max_side), background=background, backend="auto",
                         render_mode="RGB").colors
    return to_uint8(colours[0])


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    with atomic_write(path, "wb") as handle:
        Image.fromarray(image).save(handle, format="PNG")
    return Path(path)
