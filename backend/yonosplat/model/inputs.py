"""The network's input geometry: each image resized to cover the input size and centre-cropped,
with the map between original and crop pixels that carries K both ways.

    views = prepare_views(arrays, size=(224, 224), intrinsics=K)  # network input + K mapping

numpy and OpenCV only (decoding is yonosplat.io.images). Pixel (i, j) covers
[i, i+1] x [j, j+1], so its centre is at (i + 0.5, j + 0.5), as in the renderer and the network.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..errors import InputError
from ..io.checks import check_pinhole
from ..io.images import as_rgb8


@dataclass(frozen=True)
class CropTransform:
    """How one original image became the network input: model_xy = original_xy * scale + offset.

    ``scale`` comes from the resize (slightly different in x and y because the resized size
    is rounded to whole pixels), ``offset`` is minus the centre-crop origin.
    """

    scale_x: float
    scale_y: float
    offset_x: float
    offset_y: float

    @property
    def matrix(self) -> np.ndarray:
        """3x3 matrix S with model_homogeneous = S @ original_homogeneous."""
        return np.array(
            [[self.scale_x, 0.0, self.offset_x], [0.0, self.scale_y, self.offset_y], [0.0, 0.0, 1.0]],
            dtype=np.float64,
        )

    def to_model(self, points_xy: np.ndarray) -> np.ndarray:
        points = np.asarray(points_xy, dtype=np.float64)
        return points * [self.scale_x, self.scale_y] + [self.offset_x, self.offset_y]

    def to_original(self, points_xy: np.ndarray) -> np.ndarray:
        points = np.asarray(points_xy, dtype=np.float64)
        return (points - [self.offset_x, self.offset_y]) / [self.scale_x, self.scale_y]

    def k_to_model(self, k: np.ndarray) -> np.ndarray:
        """Pixel K of the original image -> pixel K of the network input (K' = S K)."""
        return self.matrix @ np.asarray(k, dtype=np.float64)

    def k_to_original(self, k_model: np.ndarray) -> np.ndarray:
        """Pixel K of the network input -> pixel K of the original image (K = S^-1 K')."""
        return np.linalg.solve(self.matrix, np.asarray(k_model, dtype=np.float64))


@dataclass
class PreparedViews:
    """The network input and everything needed to map cameras back to the original images."""

    pixels: np.ndarray  # (V, 3, H, W) float32 in [0, 1]
    crops: list[CropTransform]  # per view: original pixel coords -> model pixel coords
    image_sizes: np.ndarray  # (V, 2) int32, (width, height) of the originals
    model_size: tuple[int, int]  # (width, height) of the network input
    model_intrinsics: np.ndarray | None  # (V, 3, 3) float64 pixel K in the crop; None if not given

    @property
    def num_views(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def crops_uint8(self) -> np.ndarray:
        """(V, H, W, 3) uint8: the network input as images (for previews and reports)."""
        return np.round(self.pixels.transpose(0, 2, 3, 1) * 255.0).astype(np.uint8)

    def k_to_model(self, k: np.ndarray, view: int) -> np.ndarray:
        return self.crops[view].k_to_model(k)

    def k_to_original(self, k_model: np.ndarray, view: int) -> np.ndarray:
        return self.crops[view].k_to_original(k_model)

    def normalized_model_intrinsics(self) -> np.ndarray | None:
        """(V, 3, 3) K of the crop divided by its width (row 0) and height (row 1)."""
        if self.model_intrinsics is None:
            return None
        width, height = self.model_size
        return self.model_intrinsics * np.array([[1.0 / width], [1.0 / height], [1.0]])


def crop_transform(width: int, height: int, target_width: int, target_height: int) -> tuple[CropTransform, tuple[int, int]]:
    """Resize-to-cover then centre-crop: returns the transform and the resized (w, h) before cropping."""
    scale = max(target_width / width, target_height / height)
    resized_w = max(target_width, int(round(width * scale)))
    resized_h = max(target_height, int(round(height * scale)))
    left = (resized_w - target_width) // 2
    top = (resized_h - target_height) // 2
    # The actual per-axis factors of the resize (cv2 maps pixel edges to pixel edges).
    transform = CropTransform(resized_w / width, resized_h / height, -float(left), -float(top))
    return transform, (resized_w, resized_h)


def _cover_and_crop(array: np.ndarray, target_w: int, target_h: int, smooth: bool) -> tuple[CropTransform, np.ndarray]:
    """Resize ``array`` (H, W[, C]) to cover (target_w, target_h) and centre-crop it.

    ``smooth`` picks INTER_AREA to shrink and INTER_CUBIC to enlarge (images); otherwise
    INTER_NEAREST, so that a depth map never blends a foreground and a background depth
    into a surface that is not there."""
    height, width = array.shape[:2]
    transform, (resized_w, resized_h) = crop_transform(width, height, target_w, target_h)
    if (resized_w, resized_h) != (width, height):
        if smooth:
            interpolation = cv2.INTER_AREA if resized_w * resized_h < width * height else cv2.INTER_CUBIC
        else:
            interpolation = cv2.INTER_NEAREST
        array = cv2.resize(array, (resized_w, resized_h), interpolation=interpolation)
    left, top = int(-transform.offset_x), int(-transform.offset_y)
    return transform, array[top : top + target_h, left : left + target_w]


def prepare_depths(depths: Sequence[np.ndarray], size: tuple[int, int] = (224, 224)) -> np.ndarray:
    """(V, H, W) float32 depth maps cropped exactly as `prepare_views` crops their images
    (``size`` = (width, height)); nearest-neighbour resampling, 0 stays "unknown"."""
    target_w, target_h = int(size[0]), int(size[1])
    return np.stack([_cover_and_crop(np.asarray(d, dtype=np.float32), target_w, target_h, smooth=False)[1]
                     for d in depths])


def validate_intrinsics(k: np.ndarray, name: str, width: int | None = None, height: int | None = None) -> np.ndarray:
    """A pixel K as float64 3x3, or InputError naming the view and what is wrong; with the
    image's size, also unless it can belong to a real camera (io.checks.check_pinhole)."""
    try:
        matrix = np.asarray(k, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"intrinsics of {name} are not numbers; give a 3x3 pixel matrix K") from None
    if matrix.shape != (3, 3):
        raise InputError(f"intrinsics of {name} have shape {matrix.shape}; give a 3x3 pixel matrix K")
    if not np.all(np.isfinite(matrix)):
        raise InputError(f"intrinsics of {name} contain NaN or infinity: {matrix.tolist()}")
    if matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
        raise InputError(
            f"intrinsics of {name} have a non-positive focal length (fx={matrix[0, 0]}, fy={matrix[1, 1]}); "
            "focal lengths are in pixels and must be positive"
        )
    if not np.allclose(matrix[2], [0.0, 0.0, 1.0]) or matrix[1, 0] != 0.0:
        raise InputError(f"intrinsics of {name} are not an upper-triangular K with last row (0, 0, 1): {matrix.tolist()}")
    if width is not None and height is not None:
        check_pinhole(f"intrinsics of {name}", float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]),
                      float(matrix[1, 2]), width, height, names=("fx", "fy", "cx", "cy"))
    return matrix


def prepare_views(
    images: Sequence[np.ndarray],
    size: tuple[int, int] = (224, 224),
    intrinsics: Sequence[np.ndarray] | np.ndarray | None = None,
    names: Sequence[str] | None = None,
) -> PreparedViews:
    """Resize each image to cover ``size`` = (width, height), centre-crop it, and map K.

    Shrinking uses cv2.INTER_AREA (averages the source pixels, so no aliasing); enlarging
    uses cv2.INTER_CUBIC (sharper than linear; overshoot is clipped to [0, 255]).
    ``intrinsics``, if given, holds one pixel K per image, for that image's own size, so
    images of different sizes map independently.
    """
    target_w, target_h = int(size[0]), int(size[1])
    if target_w < 1 or target_h < 1:
        raise InputError(f"model input size must be positive, got {size}")
    if len(images) == 0:
        raise InputError("no images given to prepare")
    names = list(names) if names is not None else [f"view {i}" for i in range(len(images))]
    if len(names) != len(images):
        raise InputError(f"{len(names)} names given for {len(images)} images")
    if intrinsics is not None and len(intrinsics) != len(images):
        raise InputError(f"{len(intrinsics)} intrinsics given for {len(images)} images; give one 3x3 K per image")

    pixels = np.empty((len(images), 3, target_h, target_w), dtype=np.float32)
    crops, image_sizes, model_k = [], [], []
    for view, (image, name) in enumerate(zip(images, names)):
        rgb = as_rgb8(image, name)
        height, width = rgb.shape[:2]
        transform, crop = _cover_and_crop(rgb, target_w, target_h, smooth=True)
        pixels[view] = crop.transpose(2, 0, 1).astype(np.float32) / 255.0
        crops.append(transform)
        image_sizes.append((width, height))
        if intrinsics is not None:
            model_k.append(transform.k_to_model(validate_intrinsics(intrinsics[view], name, width, height)))

    return PreparedViews(
        pixels=pixels,
        crops=crops,
        image_sizes=np.array(image_sizes, dtype=np.int32),
        model_size=(target_w, target_h),
        model_intrinsics=np.stack(model_k) if intrinsics is not None else None,
    )
