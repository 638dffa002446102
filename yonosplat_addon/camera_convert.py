"""Camera conventions: OpenCV (the backend) <-> Blender, both directions, pure numpy.

OpenCV cameras look along +z with image y pointing down; Blender cameras look along
-z with y up. The same camera-to-world matrix therefore differs by a flip of the
camera's y and z axes:  matrix_world = c2w @ diag(1, -1, -1, 1)  (and back again, the
flip is its own inverse).

Blender's lens shift is measured in units of the image side the sensor is fitted to
(the width for a horizontal fit, the longer side for AUTO), so for portrait images
the shift is not (W/2 - cx) / max(W, H).

Intrinsics use continuous pixel coordinates: the image spans [0, W] x [0, H], so a
centred principal point is (W/2, H/2). Blender has square pixels; fx is used and fy is
reported by ``intrinsics_from_blender`` as equal to fx.

No bpy import here: the functions take plain numbers so tests and the batch command
can use them anywhere. What bad camera data can cause is an InputError (a ValueError too);
a wrong call (matrix shape, sensor fit) is a plain ValueError.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from yonosplat.core.geometry import (  # opencv_to_opengl flips y and z: OpenCV camera <-> Blender camera
    BLENDER_SENSOR_WIDTH_MM, opencv_to_opengl, pinhole_to_blender_lens)
from yonosplat.errors import InputError

# The Z-up option: maps the OpenCV world (x right, y down, z forward of camera 0) to
# Blender's Z-up world by x -> X, y -> -Z, z -> Y, i.e. a rotation of -90 degrees
# about X. Camera 0 then looks along +Y with its image "up" along +Z.
ZUP_FROM_OPENCV = np.array(
    [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
ZUP_ROTATION_X_RADIANS = -np.pi / 2

@dataclass
class BlenderCameraSettings:
    """What to put on a ``bpy.types.Camera`` (and the scene's render size)."""

    lens: float  # mm
    sensor_width: float  # mm
    sensor_fit: str  # always "HORIZONTAL" when made from K
    shift_x: float
    shift_y: float
    width: int  # render resolution, pixels
    height: int


def opencv_c2w_to_blender_matrix(c2w: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world (4x4) -> Blender camera ``matrix_world``."""
    return opencv_to_opengl(_as_4x4(c2w, "c2w"))


def blender_matrix_to_opencv_c2w(matrix_world) -> np.ndarray:
    """Blender camera ``matrix_world`` -> OpenCV camera-to-world, with any object scale removed."""
    m = _as_4x4(matrix_world, "matrix_world").copy()
    lengths = np.linalg.norm(m[:3, :3], axis=0)
    if np.any(lengths < 1e-12):
        raise InputError("camera matrix_world has a zero scale axis; reset the camera's scale to 1")
    m[:3, :3] /= lengths
    return opencv_to_opengl(m)


def intrinsics_to_blender(
    K: np.ndarray, width: int, height: int, sensor_width: float = BLENDER_SENSOR_WIDTH_MM
) -> BlenderCameraSettings:
    """Pixel K of a W x H image -> Blender lens/shift with a horizontal sensor fit."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics must be a 3x3 matrix, got shape {K.shape}")
    if width <= 0 or height <= 0:
        raise InputError(f"image size must be positive, got {width}x{height}")
    if not K[0, 0] > 0:
        raise InputError(f"focal length fx must be positive, got {K[0, 0]}")
    # The shifts' unit was checked with world_to_camera_view on portrait and landscape images.
    lens, shift_x, shift_y = pinhole_to_blender_lens(K, width, height, sensor_width)
    return BlenderCameraSettings(lens=lens, sensor_width=float(sensor_width), sensor_fit="HORIZONTAL",
                                 shift_x=shift_x, shift_y=shift_y, width=int(width), height=int(height))


def intrinsics_from_blender(
    lens: float,
    sensor_width: float,
    sensor_height: float,
    sensor_fit: str,
    shift_x: float,
    shift_y: float,
    width: int,
    height: int,
) -> np.ndarray:
    """Blender camera settings rendered at W x H -> pixel K (square pixels)."""
    if width <= 0 or height <= 0:
        raise InputError(f"image size must be positive, got {width}x{height}")
    # The fitted image side spans the sensor; shifts are in units of that same side.
    if sensor_fit == "AUTO":
        # AUTO fits sensor_width to the longer image side.
        fitted_px, sensor_mm = max(width, height), sensor_width
    elif sensor_fit == "HORIZONTAL":
        fitted_px, sensor_mm = width, sensor_width
    elif sensor_fit == "VERTICAL":
        fitted_px, sensor_mm = height, sensor_height
    else:
        raise ValueError(f"unknown sensor_fit {sensor_fit!r}")
    focal_px = lens * fitted_px / sensor_mm
    cx = width / 2.0 - shift_x * fitted_px
    cy = height / 2.0 + shift_y * fitted_px
    return np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])


def project_opencv(K: np.ndarray, c2w: np.ndarray, point_world: np.ndarray) -> np.ndarray:
    """Pinhole projection of a world point to pixel (u, v); used to check the conversions."""
    w2c = np.linalg.inv(_as_4x4(c2w, "c2w"))
    p = w2c[:3, :3] @ np.asarray(point_world, dtype=np.float64) + w2c[:3, 3]
    uvw = np.asarray(K, dtype=np.float64) @ p
    return uvw[:2] / uvw[2]


def _as_4x4(matrix, what: str) -> np.ndarray:
    m = np.array(matrix, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise ValueError(f"{what} must be a 4x4 (or 3x4) matrix, got shape {m.shape}")
    return m
