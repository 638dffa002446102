"""The result of a reconstruction: a Gaussian scene plus the cameras that made it.

Plain numpy arrays so that every consumer (file writers, the Blender add-on, the
worker protocol) can use it without torch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .io.rotations import SH_C0  # noqa: F401 - re-exported


class GaussianArrays:
    """What every set of Gaussians with ``means`` (N, 3) and ``sh`` (N, K, 3) can tell."""

    means: np.ndarray
    sh: np.ndarray

    @property
    def num_gaussians(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(np.sqrt(self.sh.shape[1]))) - 1

    @property
    def colors(self) -> np.ndarray:
        """(N, 3) base colour in [0, 1] (the view-independent SH band)."""
        return np.clip(SH_C0 * self.sh[:, 0] + 0.5, 0.0, 1.0).astype(np.float32)


@dataclass
class Reconstruction(GaussianArrays):
    """Gaussians in world space (OpenCV-axes world; the caller's frame when poses were given).

    Shapes: N Gaussians, V views, K = (sh_degree + 1) ** 2 SH coefficients.
    """

    means: np.ndarray  # (N, 3) float32
    covariances: np.ndarray  # (N, 3, 3) float32, world frame
    scales: np.ndarray  # (N, 3) float32 standard deviations
    rotations: np.ndarray  # (N, 4) float32 wxyz, world frame (R_c2w @ R_local)
    opacities: np.ndarray  # (N,) float32 in [0, 1]
    sh: np.ndarray  # (N, K, 3) float32; colour = SH_C0 * sh[:, 0] + 0.5 (+ higher bands)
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

    @property
    def num_views(self) -> int:
        return int(self.c2w.shape[0])

    def w2c(self) -> np.ndarray:
        return np.linalg.inv(self.c2w.astype(np.float64)).astype(np.float32)

    def subset(self, mask: np.ndarray) -> "Reconstruction":
        """A copy holding only the Gaussians where ``mask`` is true; cameras unchanged."""
        per_gaussian = {"means", "covariances", "scales", "rotations", "opacities", "sh", "view_index"}
        changes = {name: getattr(self, name)[mask] for name in per_gaussian}
        return dataclasses.replace(self, **changes)
