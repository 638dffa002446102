"""preview.png: a reconstruction rendered from its own input cameras, side by side."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..io.atomic import atomic_write


def render_preview(reconstruction, path: str | os.PathLike, max_views: int = 3, tile_size: int = 256,
                   background=(0.0, 0.0, 0.0)) -> Path:
    """Render the first ``max_views`` input views of ``reconstruction`` (at most
    ``tile_size`` pixels on the longer side each), place them in a row and write a PNG.

    Returns the path written. Uses the CPU rasterizer (a preview must not need a GPU).
    """
    rec = reconstruction
    tiles = [render_view(rec, i, tile_size, background) for i in range(min(max_views, rec.num_views))]
    height = max(t.shape[0] for t in tiles)
    canvas = np.zeros((height, sum(t.shape[1] for t in tiles), 3), dtype=np.uint8)
    x = 0
    for tile in tiles:
        canvas[: tile.shape[0], x: x + tile.shape[1]] = tile
        x += tile.shape[1]
    return write_png(path, canvas)


def render_view(rec, view: int, max_side: int, background=(0.0, 0.0, 0.0)) -> np.ndarray:
    """uint8 (H, W, 3) image of the reconstruction seen by input camera ``view``."""
    from . import rasterize

    width, height = (int(v) for v in rec.image_sizes[view])
    scale = min(1.0, max_side / max(width, height))
    out_w, out_h = max(1, round(width * scale)), max(1, round(height * scale))
    K = rec.intrinsics[view].astype(np.float64).copy()
    K[0] *= out_w / width
    K[1] *= out_h / height
    K[2] = [0, 0, 1]
    viewmat = np.linalg.inv(rec.c2w[view].astype(np.float64))
    with torch.no_grad():
        colours, _, _ = rasterize(
            torch.as_tensor(rec.means, dtype=torch.float32), None, None,
            torch.as_tensor(rec.opacities, dtype=torch.float32), torch.as_tensor(rec.sh, dtype=torch.float32),
            torch.as_tensor(viewmat, dtype=torch.float32)[None], torch.as_tensor(K, dtype=torch.float32)[None],
            out_w, out_h, sh_degree=rec.sh_degree, covars=torch.as_tensor(rec.covariances, dtype=torch.float32),
            backgrounds=torch.tensor([background], dtype=torch.float32), backend="torch")
    return to_uint8(colours[0])


def to_uint8(image: torch.Tensor) -> np.ndarray:
    return (image.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    with atomic_write(path, "wb") as handle:
        Image.fromarray(image).save(handle, format="PNG")
    return Path(path)
