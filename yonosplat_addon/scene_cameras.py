"""Scene cameras as known poses and/or intrinsics: snapshot them, then match them to images.

The snapshot is taken on Blender's main thread (it reads bpy data); matching and the
conversion to OpenCV c2w / pixel K are pure and run wherever the images are loaded.
Matching is the backend's ``yonosplat.io.cameras.match_frames``: by name first (the camera
is named after the image's relative path, file name or stem), otherwise by order (cameras
sorted by name, images in input order) when there are as many cameras as images; any
other mismatch, and a name that fits two cameras, is an error that names both sides.
Cameras read from a file (``camera_files.FileCamera``) are matched the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from yonosplat.errors import InputError
from yonosplat.io.cameras import match_frames

from . import camera_convert


@dataclass(frozen=True)
class CameraSnapshot:
    """The parts of a Blender camera object needed to make OpenCV c2w and K."""

    name: str
    matrix_world: tuple  # 4x4 nested tuples
    lens: float
    sensor_width: float
    sensor_height: float
    sensor_fit: str
    shift_x: float
    shift_y: float

    def c2w(self) -> np.ndarray:
        return camera_convert.blender_matrix_to_opencv_c2w(self.matrix_world)

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        return camera_convert.intrinsics_from_blender(
            self.lens, self.sensor_width, self.sensor_height, self.sensor_fit,
            self.shift_x, self.shift_y, width, height,
        )


def snapshot_cameras(objects) -> list[CameraSnapshot]:
    """Snapshot every camera object among ``objects`` (e.g. the selection), sorted by name."""
    snapshots = []
    for obj in objects:
        if obj.type != "CAMERA":
            continue
        cam = obj.data
        if cam.type != "PERSP":
            raise InputError(f"scene camera {obj.name!r} is {cam.type.lower()}; only perspective cameras can give poses")
        snapshots.append(
            CameraSnapshot(
                name=obj.name,
                matrix_world=tuple(tuple(row) for row in obj.matrix_world),
                lens=cam.lens,
                sensor_width=cam.sensor_width,
                sensor_height=cam.sensor_height,
                sensor_fit=cam.sensor_fit,
                shift_x=cam.shift_x,
                shift_y=cam.shift_y,
            )
        )
    return sorted(snapshots, key=lambda s: s.name)


def match_cameras(cameras: list, image_names: list[str], source: str = "the selection") -> list:
    """One camera (snapshot or FileCamera) per image, in image order; InputError naming both sides.

    ``source`` says where the cameras came from (the selection, or a camera file)."""
    if not cameras:
        raise InputError(
            "'use scene cameras' is on but no camera is selected; select one camera per image or turn the option off"
        )
    return [cameras[i] for i in match_frames([c.name for c in cameras], image_names, source, by_order=True)]


def poses_and_intrinsics(
    cameras: list[CameraSnapshot], image_sizes: list[tuple[int, int]], use_poses: bool, use_intrinsics: bool
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(c2w (V,4,4) or None, K (V,3,3) pixels or None) for matched cameras and (W, H) image sizes."""
    c2w = np.stack([cam.c2w() for cam in cameras]).astype(np.float32) if use_poses else None
    K = None
    if use_intrinsics:
        K = np.stack([cam.intrinsics(w, h) for cam, (w, h) in zip(cameras, image_sizes)]).astype(np.float32)
    return c2w, K
