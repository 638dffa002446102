"""Scene cameras as known poses and/or intrinsics: snapshot them, then match them to images.

The snapshot is taken on Blender's main thread (it reads bpy data); matching and the
conversion to OpenCV c2w / pixel K are pure and run wherever the images are loaded.
Matching is by name first (camera name == image file name or its stem), otherwise by
order (cameras sorted by name, images in input order); any other mismatch is an error
that names both sides.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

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
            raise ValueError(f"scene camera {obj.name!r} is {cam.type.lower()}; only perspective cameras can give poses")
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


def match_cameras(cameras: list[CameraSnapshot], image_names: list[str]) -> list[CameraSnapshot]:
    """One camera per image, in image order; ValueError naming both sides if they do not match."""
    if not cameras:
        raise ValueError(
            "'use scene cameras' is on but no camera is selected; select one camera per image or turn the option off"
        )
    by_name = {}
    for cam in cameras:
        by_name.setdefault(cam.name, cam)
    matched = []
    for name in image_names:
        base = os.path.basename(name)
        stem = os.path.splitext(base)[0]
        cam = by_name.get(base) or by_name.get(stem) or by_name.get(name)
        if cam is None:
            break
        matched.append(cam)
    if len(matched) == len(image_names) and len({c.name for c in matched}) == len(matched):
        return matched
    if len(cameras) == len(image_names):
        return list(cameras)
    raise ValueError(
        f"{len(cameras)} selected camera(s) ({', '.join(c.name for c in cameras)}) do not match "
        f"{len(image_names)} image(s) ({', '.join(os.path.basename(n) for n in image_names[:8])}"
        f"{', ...' if len(image_names) > 8 else ''}): name each camera after its image (file name or stem) "
        "or select exactly one camera per image, in the images' order"
    )


def poses_and_intrinsics(
    cameras: list[CameraSnapshot], image_sizes: list[tuple[int, int]], use_poses: bool, use_intrinsics: bool
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(c2w (V,4,4) or None, K (V,3,3) pixels or None) for matched cameras and (W, H) image sizes."""
    c2w = np.stack([cam.c2w() for cam in cameras]).astype(np.float32) if use_poses else None
    K = None
    if use_intrinsics:
        K = np.stack([cam.intrinsics(w, h) for cam, (w, h) in zip(cameras, image_sizes)]).astype(np.float32)
    return c2w, K
