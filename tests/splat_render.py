"""Renders of Gaussian arrays with the backend rasterizer, for tests that compare files
through what they show (order-independent, and in the units a user sees), and the small
inputs (photos, a splat PLY) that the Blender release sessions start from."""

from __future__ import annotations

import numpy as np

FIELDS = ("means", "scales", "rotations", "opacities", "sh")


def arrays_of(cloud) -> dict:
    """float64 arrays of a GaussianScene or a dict."""
    get = cloud.get if isinstance(cloud, dict) else (lambda key: getattr(cloud, key))
    return {key: np.asarray(get(key), dtype=np.float64) for key in FIELDS}


def look_at_origin(position=(0.2, -0.1, -3.2), focal=90.0, size=(96, 72)):
    """(OpenCV c2w, K) of a camera at ``position`` looking at the origin."""
    position = np.asarray(position, dtype=np.float64)
    z = -position / np.linalg.norm(position)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, np.cross(z, x), z, position
    return c2w, np.array([[focal, 0, size[0] / 2], [0, focal, size[1] / 2], [0, 0, 1]])


def render(cloud, c2w, K, size=(96, 72)) -> np.ndarray:
    import torch

    from yonosplat.render import rasterize
    from yonosplat.core.sh import evaluate_sh

    t = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in arrays_of(cloud).items()}
    directions = t["means"] - torch.as_tensor(c2w[:3, 3], dtype=torch.float32)
    directions = directions / directions.norm(dim=1, keepdim=True)
    degree = int(round(np.sqrt(t["sh"].shape[1]))) - 1
    colours = evaluate_sh(t["sh"], directions, degree)
    image, _, _ = rasterize(t["means"], t["rotations"], t["scales"], t["opacities"], colours,
                            torch.as_tensor(np.linalg.inv(c2w)[None], dtype=torch.float32),
                            torch.as_tensor(K[None], dtype=torch.float32), size[0], size[1])
    return image[0].numpy().astype(np.float64)


def psnr(a, b) -> float:
    return float(10 * np.log10(1.0 / np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2)))


def write_tiny_images(folder, rng: np.random.Generator, count: int = 2) -> None:
    """FOLDER/images/view_{i}.png: ``count`` 80x60 images of random 4-pixel blocks, drawn from
    ``rng``: the photos the Blender release sessions reconstruct."""
    from PIL import Image

    (folder / "images").mkdir(parents=True)
    for i in range(count):
        tile = rng.integers(0, 255, (15, 20, 3), dtype=np.uint8)
        Image.fromarray(tile).resize((80, 60), Image.NEAREST).save(folder / "images" / f"view_{i}.png")


def write_source_splats(path, rng: np.random.Generator, count: int = 400) -> None:
    """A 3DGS PLY of ``count`` random overlapping splats with SH degree 3, drawn from ``rng``:
    the scene the Blender release tests import, move and export."""
    from yonosplat.io.ply import write_ply

    q = rng.normal(size=(count, 4))
    sh = rng.normal(size=(count, 16, 3)) * 0.3
    sh[:, 0] *= 2.5
    write_ply(path, means=rng.uniform(-1, 1, (count, 3)), scales=rng.uniform(0.02, 0.12, (count, 3)),
              rotations=q / np.linalg.norm(q, axis=1, keepdims=True), opacities=rng.uniform(0.1, 0.95, count), sh=sh)
