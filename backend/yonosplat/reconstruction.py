"""The result of a reconstruction: a Gaussian scene, the cameras that made it, and its report.

Plain numpy arrays so that every consumer (file writers, the Blender add-on, the
worker protocol) can use it without torch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .core import Cameras, GaussianScene
from .errors import InputError


@dataclass(kw_only=True)
class Reconstruction:
    """Gaussians and their input cameras in one world (OpenCV axes; the caller's frame when poses were given).

    Shapes: N Gaussians, V views. ``scene`` holds float32 (N, ...) arrays; ``cameras`` holds
    the V input cameras once: float32 c2w and K in pixels of each *original* image, its
    (width, height) and a name per view (or none). `transformed` moves both.
    """

    scene: GaussianScene
    cameras: Cameras
    view_index: np.ndarray  # (N,) int32: which input view made each Gaussian
    predicted_focal: np.ndarray  # (V, 2) float32, (fx, fy) predicted by the network, original pixels
    model_intrinsics: np.ndarray  # (V, 3, 3) float32, pixels of the network's input crop
    model_size: tuple[int, int]  # (width, height) of the network's input
    images: np.ndarray | None = None  # (V, H, W, 3) uint8 network inputs (the crops)
    poses_given: bool = False
    intrinsics_given: bool = False
    info: dict[str, Any] = field(default_factory=dict)  # model, device, dtype, timings...

    def __post_init__(self):
        if len(self.view_index) != self.scene.num_gaussians:
            raise InputError(f"a reconstruction needs one view index per Gaussian: {len(self.view_index)} for "
                             f"{self.scene.num_gaussians} Gaussians")

    @property
    def num_gaussians(self) -> int:
        return self.scene.num_gaussians

    @property
    def num_views(self) -> int:
        return len(self.cameras)

    @property
    def sources(self) -> list[str]:
        """A name per view (file path or "array i"): the cameras' names."""
        return list(self.cameras.names)

    # The cameras' arrays in the dtypes a Reconstruction has always handed out (read-only views of `cameras`).
    @property
    def c2w(self) -> np.ndarray:
        """(V, 4, 4) float32 camera-to-world, OpenCV axes."""
        return _read_only(np.asarray(self.cameras.c2w, dtype=np.float32))

    @property
    def intrinsics(self) -> np.ndarray:
        """(V, 3, 3) float32 K in pixels of each original image."""
        return _read_only(np.asarray(self.cameras.K, dtype=np.float32))

    @property
    def image_sizes(self) -> np.ndarray:
        """(V, 2) int32 (width, height) of each original image."""
        return _read_only(np.asarray(self.cameras.sizes, dtype=np.int32))

    def w2c(self) -> np.ndarray:
        return self.cameras.w2c().astype(np.float32)

    def subset(self, mask: np.ndarray) -> "Reconstruction":
        """A copy holding only the Gaussians where ``mask`` is true (or at these indices); cameras unchanged."""
        return dataclasses.replace(self, scene=self.scene[mask], view_index=self.view_index[mask])

    def transformed(self, matrix) -> "Reconstruction":
        """The Gaussians and the cameras moved together by a 4x4 similarity ``matrix`` (rotation, uniform
        scale, translation). For any other matrix move the Gaussians alone: ``recon.scene.transformed(M)``."""
        cameras = self.cameras.transformed(matrix)
        return dataclasses.replace(self, scene=self.scene.transformed(matrix), cameras=cameras)


def _read_only(array: np.ndarray) -> np.ndarray:
    """A view that refuses writes: the cameras are changed through ``cameras``, not through it."""
    view = array.view()
    view.flags.writeable = False
    return view
