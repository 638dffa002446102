"""What the Blender render benchmarks share: the demo's reconstruction, one of its cameras
at a chosen size, the backend rasterizer's picture of it, and (Blender side) that camera
placed in a scene. Imported by bench_native_splats.py and bench_splat_render.py.
"""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def demo_reconstruction(work: Path, size: tuple[int, int]) -> tuple[Path, dict]:
    """The demo's reconstruction (made in ``work`` when out/demo has none) and its first camera at ``size``."""
    folder = REPO / "out" / "demo"
    if not (folder / "gaussians.ply").is_file():
        folder = work / "demo"
        if not (folder / "gaussians.ply").is_file():
            subprocess.run([str(REPO / ".venv" / "bin" / "yonosplat"), "reconstruct",
                            str(REPO / "backend" / "yonosplat" / "assets" / "samples" / "scene"), "--out", str(folder)],
                           check=True)
    return folder / "gaussians.ply", first_camera(folder / "transforms.json", size)


def first_camera(transforms: Path, size: tuple[int, int]) -> dict:
    """The first camera of a transforms.json with its intrinsics scaled to ``size``."""
    sys.path.insert(0, str(REPO / "backend"))
    from yonosplat.io.cameras import read_transforms

    view = read_transforms(transforms)[0]
    K = np.asarray(view.K, dtype=np.float64).copy()
    K[0] *= size[0] / view.width
    K[1] *= size[1] / view.height
    return {"c2w": np.asarray(view.c2w).tolist(), "K": K.tolist(), "size": list(size)}


def rasterized(ply: Path, frame: dict) -> np.ndarray:
    """The backend rasterizer's picture of ``ply`` through ``frame``, rounded to 8 bits as a PNG would be."""
    import torch

    from yonosplat.core.sh import evaluate_sh
    from yonosplat.io.ply import read_ply
    from yonosplat.render import rasterize

    cloud = read_ply(ply)
    t = {k: torch.as_tensor(np.asarray(getattr(cloud, k)), dtype=torch.float32)
         for k in ("means", "rotations", "scales", "opacities", "sh")}
    c2w = np.asarray(frame["c2w"])
    directions = t["means"] - torch.as_tensor(c2w[:3, 3], dtype=torch.float32)
    colours = evaluate_sh(t["sh"], directions / directions.norm(dim=1, keepdim=True), cloud.sh_degree)
    image, _, _ = rasterize(t["means"], t["rotations"], t["scales"], t["opacities"], colours,
                            torch.as_tensor(np.linalg.inv(c2w)[None], dtype=torch.float32),
                            torch.as_tensor(np.asarray(frame["K"])[None], dtype=torch.float32), *frame["size"])
    return np.round(np.clip(image[0].numpy(), 0, 1) * 255) / 255


def psnr_against(png: Path, reference: np.ndarray) -> float:
    from PIL import Image

    image = np.asarray(Image.open(png).convert("RGB"), dtype=np.float64) / 255
    return float(10 * np.log10(1 / np.mean((image - reference) ** 2)))


# ---------------------------------------------------------------------- Blender side

def import_addon_package() -> None:
    """Make ``yonosplat_addon``'s modules importable in Blender's Python without registering the add-on."""
    sys.path.insert(0, str(REPO / "backend"))
    package = types.ModuleType("yonosplat_addon")
    package.__path__ = [str(REPO / "yonosplat_addon")]
    sys.modules.setdefault("yonosplat_addon", package)


def place_camera(scene, frame: dict):
    """A camera object at ``frame`` (OpenCV c2w and K), made the scene's camera, and the render size set."""
    import bpy
    from mathutils import Matrix

    from yonosplat_addon import camera_convert
    from yonosplat_addon.scene_builder import apply_camera_settings

    width, height = frame["size"]
    data = bpy.data.cameras.new("camera")
    apply_camera_settings(data, camera_convert.intrinsics_to_blender(np.array(frame["K"]), width, height))
    camera = bpy.data.objects.new("camera", data)
    camera.matrix_world = Matrix(camera_convert.opencv_c2w_to_blender_matrix(np.array(frame["c2w"])).tolist())
    scene.collection.objects.link(camera)
    scene.camera = camera
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = width, height, 100
    return camera
