"""`Cameras`: the one camera type: OpenCV camera-to-world poses, pixel intrinsics, image sizes.

Every camera source (the network, transforms.json, COLMAP, Blender cameras) converts to
it at its edge, and the renderer takes it. numpy arrays or torch tensors, as `GaussianScene`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError
from .arrays import as_float64, is_tensor, namespace, to_tensor
from .geometry import invert_rigid, similarity_factor


@dataclass
class Cameras:
    """V pinhole cameras."""

    c2w: Any  # (V, 4, 4) camera-to-world, OpenCV axes (x right, y down, z forward)
    K: Any  # (V, 3, 3) intrinsics in pixels of each camera's own image
    sizes: Any  # (V, 2) int (width, height) in pixels
    names: list[str] = field(default_factory=list)  # one per camera, or empty

    def __post_init__(self):
        v = self.c2w.shape[0] if self.c2w.ndim == 3 else -1
        if self.c2w.shape[-2:] != (4, 4) or v < 0 or tuple(self.K.shape) != (v, 3, 3) or \
                tuple(np.shape(self.sizes)) != (v, 2):
            raise InputError(f"cameras need c2w (V, 4, 4), K (V, 3, 3) and sizes (V, 2); got "
                             f"{tuple(self.c2w.shape)}, {tuple(self.K.shape)} and {tuple(np.shape(self.sizes))}")
        if self.names and len(self.names) != v:
            raise InputError(f"cameras: {len(self.names)} names for {v} cameras")

    @classmethod
    def of_size(cls, c2w, K, width: int, height: int) -> "Cameras":
        """Cameras that all see ``width`` x ``height`` images (what one render call needs)."""
        return cls(c2w, K, np.tile([int(width), int(height)], (c2w.shape[0], 1)))

    def __len__(self) -> int:
        return int(self.c2w.shape[0])

    def __getitem__(self, key) -> "Cameras":
        """A subset: an index, a slice, a mask or index array."""
        if isinstance(key, (int, np.integer)):
            key = slice(int(key), int(key) + 1 if int(key) != -1 else None)
        names = list(np.asarray(self.names, dtype=object)[key]) if self.names else []
        return Cameras(self.c2w[key], self.K[key], np.asarray(self.sizes)[key], names)

    @property
    def widths(self) -> np.ndarray:
        return np.asarray(self.sizes)[:, 0].astype(int)

    @property
    def heights(self) -> np.ndarray:
        return np.asarray(self.sizes)[:, 1].astype(int)

    def w2c(self):
        """(V, 4, 4) world-to-camera (gsplat's viewmats)."""
        return invert_rigid(self.c2w)

    def resized(self, width: int, height: int) -> "Cameras":
        """The same cameras seeing images of ``width`` x ``height`` pixels (K's rows rescaled)."""
        rows = np.stack([width / self.widths, height / self.heights, np.ones(len(self))], -1)[:, :, None]
        K = self.K * (to_tensor(rows, self.K.device, self.K.dtype) if is_tensor(self.K) else rows)
        sizes = np.tile(np.array([[int(width), int(height)]]), (len(self), 1))
        return Cameras(self.c2w, K, sizes, list(self.names))

    def fit_within(self, max_side: int) -> "Cameras":
        """Each camera on its own: shrunk so that its longer side is at most ``max_side`` (never enlarged)."""
        out = []
        for i in range(len(self)):
            width, height = int(self.widths[i]), int(self.heights[i])
            scale = min(1.0, max_side / max(width, height))
            out.append(self[i].resized(max(1, round(width * scale)), max(1, round(height * scale))))
        return Cameras.concatenate(out)

    def transformed(self, matrix) -> "Cameras":
        """The cameras moved with a scene moved by the 4x4 ``matrix`` (as `GaussianScene.transformed`
        moves it): a rotation, a uniform scale and a translation. Each camera keeps its K and image
        size, since the scaled world seen from the moved camera makes the same picture. numpy arrays of
        the cameras' own float dtype."""
        if is_tensor(self.c2w):
            raise TypeError("transformed() works on numpy cameras")
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise InputError(f"a camera transform must be a 4x4 matrix, got shape {matrix.shape}")
        scale = similarity_factor(matrix[:3, :3]) if np.isfinite(matrix).all() else None
        if scale is None or not np.array_equal(matrix[3], [0.0, 0.0, 0.0, 1.0]):
            raise InputError("cameras move only by a rotation, a uniform scale and a translation, and this transform "
                             "also shears, mirrors or scales unevenly; move the Gaussians alone "
                             "(reconstruction.scene.transformed(matrix)) or pass a similarity")
        c2w = np.array(as_float64(self.c2w))
        c2w[:, :3, :3] = (matrix[:3, :3] / scale) @ c2w[:, :3, :3]
        c2w[:, :3, 3] = c2w[:, :3, 3] @ matrix[:3, :3].T + matrix[:3, 3]
        return Cameras(c2w.astype(self.c2w.dtype), np.array(self.K), np.array(self.sizes), list(self.names))

    @staticmethod
    def concatenate(parts: list["Cameras"]) -> "Cameras":
        xp = namespace(parts[0].c2w)
        cat = np.concatenate if xp is np else xp.cat
        names = [name for part in parts for name in part.names] if all(p.names for p in parts) else []
        return Cameras(cat([p.c2w for p in parts]), cat([p.K for p in parts]),
                       np.concatenate([np.asarray(p.sizes) for p in parts]), names)

    def to_torch(self, device=None, dtype=None) -> "Cameras":
        return dataclasses.replace(self, c2w=to_tensor(self.c2w, device, dtype), K=to_tensor(self.K, device, dtype))
