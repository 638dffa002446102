"""Camera files <-> Blender cameras, through the backend's numpy-only ``yonosplat.io.cameras``.

``FileCamera`` is a camera read from a file in OpenCV terms (c2w, pixel K, image size).
It has the same ``name`` / ``c2w()`` / ``intrinsics(w, h)`` interface as a scene-camera
snapshot, so known cameras from a file (batch ``--cameras``) and from the scene are
matched to images by the same code.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from . import camera_convert


@dataclass
class FileCamera:
    name: str  # the image file name the camera belongs to
    c2w_opencv: np.ndarray  # (4, 4)
    K: np.ndarray  # (3, 3) pixels of a width x height image
    width: int
    height: int

    def c2w(self) -> np.ndarray:
        return np.asarray(self.c2w_opencv, dtype=np.float64)

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        """K for the image as loaded, rescaled if it was resized since the file was written."""
        K = np.asarray(self.K, dtype=np.float64).copy()
        if (width, height) != (self.width, self.height):
            K[0] *= width / self.width
            K[1] *= height / self.height
        return K


def read_known_cameras(path: str) -> list[FileCamera]:
    """Cameras of a transforms.json, or of a COLMAP text model (its folder, its sparse/0, or one of its files)."""
    from yonosplat.io import cameras as camera_io

    path = os.path.abspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"camera file not found: {path}")
    if os.path.isdir(path) or path.lower().endswith(".txt"):
        folder = path if os.path.isdir(path) else os.path.dirname(path)
        nested = os.path.join(folder, "sparse", "0")
        if not os.path.isfile(os.path.join(folder, "cameras.txt")) and os.path.isfile(os.path.join(nested, "cameras.txt")):
            folder = nested
        frames = camera_io.read_colmap_text(folder)
    else:
        frames = camera_io.read_transforms(path)
    return [
        FileCamera(os.path.basename(str(f.file_path)), np.asarray(f.c2w, dtype=np.float64),
                   np.asarray(f.K, dtype=np.float64), int(f.width), int(f.height))
        for f in frames
    ]


def add_camera_object(collection, cam: FileCamera, world: np.ndarray):
    """A Blender camera object for ``cam`` (placed by ``world @ c2w``) linked into ``collection``."""
    import bpy
    from mathutils import Matrix

    from .scene_builder import apply_camera_settings

    data = bpy.data.cameras.new(cam.name)
    apply_camera_settings(data, camera_convert.intrinsics_to_blender(cam.K, cam.width, cam.height))
    obj = bpy.data.objects.new(cam.name, data)
    obj.matrix_world = Matrix((world @ camera_convert.opencv_c2w_to_blender_matrix(cam.c2w())).tolist())
    obj["yonosplat_image"] = cam.name
    collection.objects.link(obj)
    return obj


def camera_object_to_file_camera(obj, scene) -> FileCamera:
    """A Blender camera object in OpenCV terms; its image size is its own or the scene's render size."""
    data = obj.data
    width = int(data.get("yonosplat_width", 0)) or int(scene.render.resolution_x * scene.render.resolution_percentage / 100)
    height = int(data.get("yonosplat_height", 0)) or int(scene.render.resolution_y * scene.render.resolution_percentage / 100)
    K = camera_convert.intrinsics_from_blender(
        data.lens, data.sensor_width, data.sensor_height, data.sensor_fit,
        data.shift_x, data.shift_y, width, height,
    )
    c2w = camera_convert.blender_matrix_to_opencv_c2w(obj.matrix_world)
    return FileCamera(str(obj.get("yonosplat_image", obj.name)), c2w, K, width, height)


def write_cameras(path: str, format: str, camera_objects, scene) -> str:
    """Write the cameras as transforms.json (NERFSTUDIO) or COLMAP text; returns what was written."""
    from yonosplat.io import cameras as camera_io

    cams = [camera_object_to_file_camera(obj, scene) for obj in sorted(camera_objects, key=lambda o: o.name)]
    names = [c.name for c in cams]
    c2w = np.stack([c.c2w() for c in cams]).astype(np.float64)
    K = np.stack([c.K for c in cams]).astype(np.float64)
    sizes = np.array([(c.width, c.height) for c in cams], dtype=np.int64)
    path = os.path.abspath(path)
    if format == "COLMAP":
        # COLMAP text is a folder: the chosen folder, or the folder of the chosen file name.
        folder = path if (os.path.isdir(path) or not os.path.splitext(path)[1]) else os.path.dirname(path)
        camera_io.write_colmap_text(folder, c2w, K, sizes, names)
        return folder
    camera_io.write_transforms(path, c2w, K, sizes, names)
    return path
