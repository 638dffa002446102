"""The result of a reconstruction: a Gaussian scene plus the cameras that made it.

Plain numpy arrays so that every consumer (file writers, the Blender add-on, the
worker protocol) can use it without torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .core import Cameras, GaussianScene
from .core.geometry import invert_rigid


@dataclass(kw_only=True)
class Reconstruction(GaussianScene):
    """Gaussians in world space (OpenCV-axes world; the caller's frame when poses were given).

    Shapes: N Gaussians, V views, K = (sh_degree + 1) ** 2 SH coefficients. The scene's
    fields (means, scales, rotations wxyz, opacities, sh; covariances derived) are float32.
    """

    view_index: np.ndarray  # (N,) int32: which input view made each Gaussian
    c2w: np.ndarray  # (V, 4, 4) float32, OpenCV axes
    intrinsics: np.ndarray  # (V, 3, 3) float32, pixels of each *original* image
    image_sizes: np.ndarray  # (V, 2) int32, (width, height) of each original image
    predicted_focal: np.ndarray  # (V, 2) float32, (fx, fy) predicted by the network, original pixels
    model_intrinsics: np.ndarray  # (V, 3, 3) float32, pixels of the network's input crop
    model_size: tuple[int, int]  # (width, height) of the network's input
    images: np.ndarray | None = None  # (V, H, W, 3) uint8 network inputs (the crops)
    sources: list[str] = field(default_factory=list)  # a name per view (file path or "array i")
    poses_given: bool = False
    intrinsics_given: bool = False
    info: dict[str, Any] = field(default_factory=dict)  # model, device, dtype, timings...

    PER_GAUSSIAN = GaussianScene.PER_GAUSSIAN + ("view_index",)

    @property
    def num_views(self) -> int:
        return int(self.c2w.shape[0])

    @property
    def cameras(self) -> Cameras:
        """The input cameras at the original images' sizes."""
        return Cameras(self.c2w.astype(np.float64), self.intrinsics.astype(np.float64), self.image_sizes,
                       list(self.sources) if len(self.sources) == self.num_views else [])

    def w2c(self) -> np.ndarray:
        return invert_rigid(self.c2w.astype(np.float64)).astype(np.float32)

    def subset(self, mask: np.ndarray) -> "Reconstruction":
        """A copy holding only the Gaussians where ``mask`` is true; cameras unchanged."""
        return self[mask]
